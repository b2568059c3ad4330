"""Data association: which map feature explains each measurement.

* :mod:`~cmlkernel.association.compatibility` -- vectorized individual compatibility of
  all pairs (with the field-of-view pre-filter) and the incremental joint test;
* :mod:`~cmlkernel.association.nn` -- known (by label), nearest-neighbour and sequential
  compatibility nearest-neighbour association;
* :mod:`~cmlkernel.association.jcbb` -- joint compatibility branch and bound.

Every associator follows :class:`Associator` and returns a :class:`Hypothesis`;
:func:`make_associator` builds one by name (``filter.association``).
"""

from __future__ import annotations

from collections.abc import Callable

from cmlkernel.association.base import (
    AssociationConfig,
    AssociationMethod,
    Associator,
    ChiSquareTable,
    FallbackPolicy,
    Hypothesis,
    validate_measurements,
)
from cmlkernel.association.compatibility import (
    Compatibility,
    JointCompatibility,
    candidate_features,
    individual_compatibility,
    joint_nis,
)
from cmlkernel.association.jcbb import Jcbb
from cmlkernel.association.nn import (
    KnownAssociation,
    NearestNeighbour,
    SequentialCompatibilityNN,
)
from cmlkernel.errors import ConfigError

__all__ = [
    "ASSOCIATORS",
    "AssociationConfig",
    "AssociationMethod",
    "Associator",
    "ChiSquareTable",
    "Compatibility",
    "FallbackPolicy",
    "Hypothesis",
    "Jcbb",
    "JointCompatibility",
    "KnownAssociation",
    "NearestNeighbour",
    "SequentialCompatibilityNN",
    "candidate_features",
    "individual_compatibility",
    "joint_nis",
    "make_associator",
    "validate_measurements",
]

#: associator constructors by method
ASSOCIATORS: dict[AssociationMethod, Callable[[AssociationConfig], Associator]] = {
    AssociationMethod.KNOWN: KnownAssociation,
    AssociationMethod.NN: NearestNeighbour,
    AssociationMethod.SCNN: SequentialCompatibilityNN,
    AssociationMethod.JCBB: Jcbb,
}


def make_associator(
    name: AssociationMethod | str, config: AssociationConfig | None = None
) -> Associator:
    """The associator ``name`` (``known | nn | scnn | jcbb``) with ``config``.

    Raises:
        ConfigError: for an unknown name (key ``association``).
    """
    try:
        method = AssociationMethod(name)
    except ValueError:
        choices = " | ".join(m.value for m in AssociationMethod)
        raise ConfigError(f"unknown association {name!r} (choose {choices})",
                          key="association") from None
    return ASSOCIATORS[method](config or AssociationConfig())
