"""Health of the filter's state during long runs (``filter.check_health: true``).

:func:`check_health` checks, after a filter step, that the mean is finite and the
covariance finite, symmetric and positive definite, and raises
:class:`~cmlkernel.errors.HealthError` naming the step otherwise, so a run that went bad
stops where it went bad instead of writing results computed from a broken covariance.

Positive definite is tested by a Cholesky factorization of ``P + eps s I`` (``s`` the
largest variance, ``eps`` = :data:`PD_RELATIVE_TOLERANCE`): a covariance that is singular
only to round-off (a state the measurements pinned exactly) passes, one with an
eigenvalue below ``-eps s`` fails. The cost is one factorization, ``n^3 / 3`` flops, per
step: an option for soak and acceptance runs, off by default.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import LinAlgError, cho_factor

from cmlkernel.errors import HealthError
from cmlkernel.state import State

#: asymmetry allowed, relative to the largest variance
SYMMETRY_RELATIVE_TOLERANCE = 1e-9
#: negative eigenvalue allowed, relative to the largest variance
PD_RELATIVE_TOLERANCE = 1e-12


def check_health(state: State, step: int) -> None:
    """Raise :class:`HealthError` naming ``step`` unless the state's mean ``(n,)`` is
    finite and its covariance ``(n, n)`` finite, symmetric and positive definite."""
    x, P = state.mean, state.cov
    if not np.all(np.isfinite(x)):
        bad = int(np.flatnonzero(~np.isfinite(x))[0])
        raise HealthError(f"step {step}: state mean holds a non-finite value (index {bad} "
                          f"of {x.size})")
    if not np.all(np.isfinite(P)):
        raise HealthError(f"step {step}: state covariance holds non-finite values")
    scale = max(float(np.max(np.abs(np.diag(P)))), np.finfo(float).tiny)
    asym = float(np.max(np.abs(P - P.T)))
    if asym > SYMMETRY_RELATIVE_TOLERANCE * scale:
        raise HealthError(f"step {step}: state covariance is not symmetric (largest "
                          f"|P - P^T| = {asym:.3g}, largest variance {scale:.3g})")
    try:
        cho_factor(P + PD_RELATIVE_TOLERANCE * scale * np.eye(P.shape[0]), lower=True,
                   check_finite=False)
    except LinAlgError:
        lo = float(np.min(np.linalg.eigvalsh(P)))
        raise HealthError(f"step {step}: state covariance is not positive definite "
                          f"(smallest eigenvalue {lo:.3g}, largest variance "
                          f"{scale:.3g})") from None
