"""Individual and joint compatibility of measurement-feature pairings.

Individual compatibility (paper 001, section 4; Neira & Tardos 2001, section 2): a
measurement ``z_i`` and a feature ``F_j`` are compatible when the Mahalanobis distance of
the innovation ``nu_ij = z_i - h_j(x)`` (angles wrapped),

    D2_ij = nu_ij^T S_ij^-1 nu_ij,
    S_ij  = H_r P_rr H_r^T + H_r P_rj H_j^T + H_j P_jr H_r^T + H_j P_jj H_j^T + R_i,

is inside the chi-square gate of ``dim z_i`` degrees of freedom. :func:`individual_compatibility`
evaluates every pair at once: features are grouped by type and measurements by (kind,
sensor mounting), each feature type's ``predict`` runs once over the stacked feature states
``(f, dim)`` of a group, and the ``m x f`` distances come from one batched solve; a kind
whose measurements come from many mountings (the transducers of a sonar ring) is one
group whose prediction is batched over the measurements' sensor poses too. Candidates
are first pre-filtered with the feature types' ``in_view`` test so that the cost does not
grow with the whole map.

Joint compatibility (Neira & Tardos 2001, section 3): a hypothesis ``H`` pairing several
measurements is compatible when the joint NIS of the stacked innovation,
``D2_H = nu_H^T S_H^-1 nu_H`` with ``S_H = H_H P H_H^T + R_H``, is inside the chi-square gate
of ``dim nu_H`` degrees of freedom. The cross terms between pairings come from the state
covariance (every pairing depends on the robot pose). :class:`JointCompatibility` extends
``D2_H`` incrementally when a pairing is appended, through a block update of the Cholesky
factor of ``S_H``; :func:`joint_nis` is the direct computation through the EKF.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Hashable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, cast

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import cholesky
from scipy.special import chdtri

from cmlkernel import geometry as geo
from cmlkernel.association.base import AssociationConfig, ChiSquareTable, Hypothesis
from cmlkernel.association.spatial import positioned, view_index
from cmlkernel.errors import AssociationError, CovarianceError
from cmlkernel.feature import FeatureType
from cmlkernel.linalg import mahalanobis_squared, mahalanobis_squared_many, symmetrized
from cmlkernel.state import ROBOT_ID, Entity, EntityKind
from cmlkernel.types import Measurement, Pairing, prediction_group

if TYPE_CHECKING:
    from cmlkernel.ekf import Linearized
    from cmlkernel.stages import FilterReader, StateReader

Array = NDArray[np.float64]


# ---------------------------------------------------------------------------------------
# individual compatibility
# ---------------------------------------------------------------------------------------
@dataclass
class _Block:
    """Innovations and Jacobians of one group: measurements ``rows`` of one kind and
    sensor mounting against features ``cols`` of one type.

    ``nu`` ``(m_g, f_g, k)``, ``H_pose`` ``(s, f_g, k, 3)`` (robot pose, world frame),
    ``H_feature`` ``(s, f_g, k, d)``, ``S`` ``(m_g, f_g, k, k)``; ``s`` is 1 when the rows
    share one sensor mounting, else ``m_g`` (one Jacobian per row).
    """

    rows: NDArray[np.intp]
    cols: NDArray[np.intp]
    nu: Array
    H_pose: Array
    H_feature: Array
    S: Array


@dataclass
class Compatibility:
    """Individual compatibility of ``m`` measurements with ``f`` candidate features.

    Attributes:
        measurements: the batch ``(m)``.
        features: the candidate feature entities ``(f)``, after the view pre-filter.
        d2: ``(m, f)`` squared Mahalanobis distances; ``inf`` where the feature's type cannot
            explain the measurement's kind or its pre-gate refused the pair.
        gate: ``(m, f)`` individual compatibility (``d2`` inside the chi-square gate).
        threshold: ``(m,)`` the chi-square gate of each measurement (dof = its size).
        near: ``(m, f)`` ``d2`` inside the wider new-feature gate (a superset of ``gate``).
        near_threshold: ``(m,)`` the new-feature gate of each measurement.
    """

    measurements: tuple[Measurement, ...]
    features: tuple[Entity, ...]
    d2: Array
    gate: NDArray[np.bool_]
    threshold: Array
    near: NDArray[np.bool_]
    near_threshold: Array
    _where: dict[tuple[int, int], tuple[int, int, int]]
    _blocks: list[_Block]

    @property
    def feature_ids(self) -> NDArray[np.intp]:
        return np.array([e.id for e in self.features], dtype=np.intp)

    def pair(self, i: int, j: int) -> tuple[Array, Array, Array, Array]:
        """Innovation ``(k,)``, ``H_pose`` ``(k, 3)``, ``H_feature`` ``(k, d)`` and
        ``S_ij`` ``(k, k)`` of measurement ``i`` with candidate ``j`` (column of ``d2``)."""
        try:
            b, r, c = self._where[(i, j)]
        except KeyError:
            raise AssociationError(
                f"measurement {i} cannot be paired with feature {self.features[j].id}"
            ) from None
        blk = self._blocks[b]
        s = r if blk.H_pose.shape[0] > 1 else 0
        return blk.nu[r, c], blk.H_pose[s, c], blk.H_feature[s, c], blk.S[r, c]

    def candidates(self, i: int) -> list[int]:
        """Candidate columns individually compatible with measurement ``i``, nearest first."""
        cols = np.flatnonzero(self.gate[i])
        return [int(c) for c in cols[np.argsort(self.d2[i, cols], kind="stable")]]


def jacobian_points(ekf: FilterReader, ents: Sequence[Entity]) -> tuple[Array, Array] | None:
    """Robot pose ``(3,)`` and feature states ``(f, d)`` where association evaluates the
    measurement Jacobians of its gates, or ``None`` for the current estimate.

    The truth with ``ideal`` linearization; the current estimate with ``standard`` and
    ``fej``. First-estimate Jacobians keep the filter's unobservable directions in its
    *updates*, but a gate must describe the innovation it tests, which is computed at
    the current estimate: once a loop closure has moved a feature (or the robot) away
    from its first estimate, the relative vector in the first-estimate Jacobian points
    elsewhere and the gate's ``S`` no longer describes that innovation (a feature's own
    returns can fall outside it and become duplicate features next to it).
    """
    from cmlkernel.ekf import Linearization

    if ekf.linearization is not Linearization.IDEAL:
        return None
    robot = ekf.state.entity(ROBOT_ID)
    pose = np.asarray(ekf.lin_point(robot), dtype=float)
    X = np.stack([np.asarray(ekf.lin_point(e), dtype=float) for e in ents])
    return pose, X


def _view_limits(m: Measurement, config: AssociationConfig) -> tuple[float, float]:
    attrs = m.attrs or {}
    return float(attrs.get("max_range", config.max_range)), float(attrs.get("fov", config.fov))


def _overrides_pregate(ft: FeatureType) -> bool:
    return (type(ft).pregate is not FeatureType.pregate
            or type(ft).pregate_batch is not FeatureType.pregate_batch)


def candidate_features(
    ekf: FilterReader,
    measurements: Sequence[Measurement],
    candidates: Sequence[int] | None,
    config: AssociationConfig,
) -> list[Entity]:
    """Feature entities that may explain some measurement of the batch: ``candidates`` (or
    every feature of the state), kept when their type explains one of the batch's kinds
    and ``in_view`` accepts them for one of the batch's sensors (range and field of view
    from the measurement's ``attrs`` or the config, plus ``config.view_margin``).

    The field of view is widened on each side by the robot's heading uncertainty, ``n``
    sigma with ``n^2`` the 1-dof chi-square quantile at ``config.gate_probability``: an
    error of the estimated heading rotates the view about the robot, so a landmark at
    the edge of the true view is predicted outside the estimated one by that error at
    every distance, which a margin in metres cannot cover (at a loop closure of scenario
    (c) the returns of two mapped landmarks at 88 deg of bearing were predicted at 96 deg,
    outside the 90 deg half-view plus the margin, and became duplicate features). The
    range test keeps the margin in metres alone.
    """
    state = ekf.state
    if not measurements:
        return []
    heading_sigma = math.sqrt(max(float(state.cov_at(2, 2)), 0.0))
    widen = 2.0 * math.sqrt(float(chdtri(1, 1.0 - config.gate_probability))) * heading_sigma
    n_sigma = math.sqrt(float(chdtri(2, 1.0 - config.gate_probability)))
    robot_sigma = math.sqrt(max(float(np.linalg.eigvalsh(state.robot_cov[:2, :2])[-1]), 0.0))
    robot = state.robot.copy()
    views: dict[tuple[Hashable, bytes, float, float], Measurement] = {}
    for m in measurements:
        views.setdefault((m.kind, m.sensor.tobytes(), *_view_limits(m, config)), m)
    if candidates is None:
        ents = _indexed_candidates(state, views, robot, robot_sigma, n_sigma, config)
    else:
        ents = [state.entity(int(c)) for c in candidates]
        for e in ents:
            if e.kind is not EntityKind.FEATURE:
                raise AssociationError(
                    f"candidate entity {e.id} is a {e.kind.value}, not a feature"
                )
    if not ents:
        return []
    by_type: dict[str, list[Entity]] = {}
    for e in ents:
        by_type.setdefault(str(e.ftype), []).append(e)
    keep: set[int] = set()
    for name, group in by_type.items():
        ft = group[0].feature_type()
        idx = np.array([e.offset for e in group])[:, None] + np.arange(group[0].dim)
        X = state.mean[idx]
        margins = _range_margins(state, idx, ft.state_angles, robot_sigma, n_sigma)
        mask = np.zeros(len(group), dtype=bool)
        by_position = positioned(name)
        for (kind, _, max_range, fov), m in views.items():
            if kind not in ft.measurement_kinds:
                continue
            fov = min(fov + widen, 2.0 * math.pi)
            if math.isinf(max_range) and fov >= 2.0 * math.pi:
                mask[:] = True
                break
            sp = geo.compose(robot, m.sensor)
            if by_position and not math.isinf(max_range):
                # the type's range test is ``|p - sensor| <= range + margin`` and the rest
                # of its test does not depend on the range: one call at the largest
                # extension, then each feature's own range
                ok = np.asarray(ft.in_view(sp, X, max_range + float(margins.max()), fov,
                                           config.view_margin), dtype=bool)
                d = X[:, :2] - sp[:2]
                r = np.hypot(d[:, 0], d[:, 1])
                mask |= ok & (r <= (max_range + margins) + config.view_margin)
                continue
            for extra in np.unique(margins):
                sel = np.flatnonzero(margins == extra)
                mask[sel] |= np.asarray(ft.in_view(sp, X[sel], max_range + float(extra), fov,
                                                   config.view_margin), dtype=bool)
        keep.update(e.id for e, k in zip(group, mask, strict=True) if k)
    return [e for e in ents if e.id in keep]


def _indexed_candidates(
    state: StateReader, views: Mapping[tuple[Hashable, bytes, float, float], Measurement],
    robot: Array, robot_sigma: float, n_sigma: float, config: AssociationConfig,
) -> list[Entity]:
    """Every feature of ``state`` that the view test of :func:`candidate_features` may
    accept for one of ``views``, in storage order, from the state's spatial index
    (:mod:`cmlkernel.association.spatial`): the features near the sensors, plus those
    the index cannot place. All the features when some view has no range limit."""
    ranges = [v[2] for v in views]
    if not ranges or any(math.isinf(r) for r in ranges):
        return state.features()
    index = view_index(state, max(0.5 * max(ranges), 1.0))
    radius = max(ranges) + config.view_margin + VIEW_MARGIN_STEP
    centres = [geo.compose(robot, m.sensor)[:2] for m in views.values()]
    ids = index.candidates(state, centres, radius, robot_sigma, n_sigma)
    ents = [state.entity(i) for i in ids]
    ents.sort(key=lambda e: e.offset)
    return ents


#: the range extensions of :func:`candidate_features` are rounded up to multiples of this
#: (m), so that features of similar uncertainty share one ``in_view`` call
VIEW_MARGIN_STEP = 0.05


def _range_margins(
    state: StateReader, idx: NDArray[np.intp], angles: Sequence[int], robot_sigma: float,
    n_sigma: float,
) -> Array:
    """Per-feature extension (m) of the sensor range in the view pre-filter: ``n_sigma``
    times the feature's position uncertainty relative to the robot, rounded up to
    :data:`VIEW_MARGIN_STEP` (the fixed ``view_margin`` comes on top).

    For a type whose first two state components are a position (not angles) that is the
    largest std of ``p_f - p_r``, covariance ``P_ff + P_rr - P_fr - P_rf`` (2 x 2 blocks of
    the positions); for other types the largest std of the robot position plus that of
    the feature's non-angle components. A feature re-observed after a long absence is
    predicted where the uncertain robot and map put it: at the end of a lap (robot
    position sigma 0.34 m) a landmark 11.9 m away was predicted 0.6 m beyond a 12 m range
    plus a fixed 0.5 m margin, left out of the candidates, and its return became a
    duplicate feature next to it. Only the range is extended: the angular test keeps the
    fixed margin (widened by the heading uncertainty), since a margin in metres at a
    close feature's distance is a wide angle, and a clutter return at the edge of the
    view then paired with features that could not have produced it.
    """
    f, d = idx.shape
    if d >= 2 and 0 not in angles and 1 not in angles:
        pos = idx[:, :2]  # (f, 2)
        Pff = state.cov_at(pos[:, :, None], pos[:, None, :])  # (f, 2, 2)
        Pfr = state.cov_at(pos[:, :, None], np.arange(2)[None, None, :])  # (f, 2, 2)
        C = Pff + state.robot_cov[:2, :2] - Pfr - np.swapaxes(Pfr, 1, 2)
        a, b, c = C[:, 0, 0], C[:, 0, 1], C[:, 1, 1]
        lam = 0.5 * (a + c) + np.sqrt(np.maximum(0.25 * (a - c) ** 2 + b * b, 0.0))
        extra = n_sigma * np.sqrt(np.maximum(lam, 0.0))
    else:
        lin = [k for k in range(d) if k not in set(angles)]
        var = state.cov_at(idx[:, lin], idx[:, lin]) if lin else np.zeros((f, 1))
        extra = n_sigma * (robot_sigma + np.sqrt(np.maximum(var.max(axis=1), 0.0)))
    return np.ceil(extra / VIEW_MARGIN_STEP) * VIEW_MARGIN_STEP


def _merge_mountings(
    groups: dict[tuple[Hashable, int, bytes], list[int]], many: int = 4,
) -> dict[tuple[Hashable, int, bytes], list[int]]:
    """Merge the groups of one (kind, size) when it comes from at least ``many`` sensor
    mountings (a sonar ring): one group, predicted with per-row sensor poses."""
    by_kind: dict[tuple[Hashable, int], list[tuple[Hashable, int, bytes]]] = {}
    for key in groups:
        by_kind.setdefault(key[:2], []).append(key)
    out: dict[tuple[Hashable, int, bytes], list[int]] = {}
    for kk, keys in by_kind.items():
        if len(keys) >= many:
            out[(kk[0], kk[1], b"")] = sorted(i for key in keys for i in groups[key])
        else:
            for key in keys:
                out[key] = groups[key]
    return out


def individual_compatibility(
    ekf: FilterReader,
    measurements: Sequence[Measurement],
    features: Sequence[Entity],
    chi2: ChiSquareTable,
    near_chi2: ChiSquareTable | None = None,
) -> Compatibility:
    """Mahalanobis distance of every measurement-feature pair, vectorized per group.

    Args:
        ekf: the filter; measurements are taken from its current robot pose.
        measurements: the batch ``(m)``; kinds and sizes may differ.
        features: candidate feature entities ``(f)`` (see :func:`candidate_features`).
        chi2: the gate quantiles (probability of the individual gate).
        near_chi2: the quantiles of the wider new-feature gate (default: ``chi2``).

    Returns:
        the :class:`Compatibility` of the ``m x f`` pairs.
    """
    state = ekf.state
    m, f = len(measurements), len(features)
    d2 = np.full((m, f), np.inf)
    threshold = np.array([chi2(mm.dim) for mm in measurements])
    near_t = threshold if near_chi2 is None else np.array([near_chi2(mm.dim)
                                                            for mm in measurements])
    where: dict[tuple[int, int], tuple[int, int, int]] = {}
    blocks: list[_Block] = []
    if m == 0 or f == 0:
        return Compatibility(tuple(measurements), tuple(features), d2, d2 < 0, threshold,
                             d2 < 0, near_t, where, blocks)
    robot = state.robot.copy()
    lin = jacobian_points(ekf, features)
    Prr = state.robot_cov
    # measurements grouped by (kind, size, sensor mounting); a kind seen from many
    # mountings (a sonar ring) makes one group with per-row sensor poses
    mgroups: dict[tuple[Hashable, int, bytes], list[int]] = {}
    for i, mm in enumerate(measurements):
        mgroups.setdefault(prediction_group(mm), []).append(i)
    mgroups = _merge_mountings(mgroups)
    # features grouped by type
    fgroups: dict[str, list[int]] = {}
    for j, e in enumerate(features):
        fgroups.setdefault(str(e.ftype), []).append(j)
    for cols_l in fgroups.values():
        ft = features[cols_l[0]].feature_type()
        cols = np.array(cols_l, dtype=np.intp)
        ents = [features[j] for j in cols_l]
        dim = ents[0].dim
        idx = np.array([e.offset for e in ents])[:, None] + np.arange(dim)  # (f_g, d)
        X = state.mean[idx]  # (f_g, d)
        Pff = state.cov_at(idx[:, :, None], idx[:, None, :])  # (f_g, d, d)
        Prf = state.cov_at(np.arange(3)[None, :, None], idx[:, None, :])  # (f_g, 3, d)
        for (kind, k, _), rows_l in mgroups.items():
            if kind not in ft.measurement_kinds:
                continue
            rows = np.array(rows_l, dtype=np.intp)
            sensors = np.stack([measurements[i].sensor for i in rows_l])  # (m_g, 3)
            shared = bool(np.all(sensors == sensors[0]))
            if shared:
                sensor = sensors[0]
                est = ft.predict(robot, X, kind, sensor)
                jac = est if lin is None else ft.predict(lin[0], lin[1][cols], kind, sensor)
                Hr = np.broadcast_to(jac.H_pose, (len(cols), k, 3))[None]
                Hf = np.broadcast_to(jac.H_feature, (len(cols), k, dim))[None]
                sps = np.broadcast_to(geo.compose(robot, sensor), sensors.shape)
            else:  # one sensor pose per row: (m_g, f_g, ...) predictions
                sps, Ja, _ = geo.compose(robot, sensors, jacobians=True)
                est = ft.measure(sps[:, None, :], X[None], kind)
                if lin is None:
                    jac = est
                else:
                    spl, Ja, _ = geo.compose(lin[0], sensors, jacobians=True)
                    jac = ft.measure(spl[:, None, :], lin[1][cols][None], kind)
                g = (len(rows_l), len(cols), k)
                Hr = np.broadcast_to(jac.H_pose, g + (3,)) @ Ja[:, None]
                Hf = np.broadcast_to(jac.H_feature, g + (dim,))
            HrP = Hr @ Prr + Hf @ np.swapaxes(Prf, 1, 2)  # (s, f_g, k, 3): H P_{:, r}
            HfP = Hr @ Prf + Hf @ Pff  # (s, f_g, k, d): H P_{:, f}
            S0 = HrP @ np.swapaxes(Hr, -1, -2) + HfP @ np.swapaxes(Hf, -1, -2)  # (s, f_g, k, k)
            Z = np.stack([measurements[i].z for i in rows_l])  # (m_g, k)
            Rm = np.stack([measurements[i].R for i in rows_l])  # (m_g, k, k)
            z_hat = np.asarray(est.z)[None, :, :] if shared else np.asarray(est.z)
            nu = ft.innovation(Z[:, None, :], z_hat, kind)
            S = S0 + Rm[:, None]
            S = 0.5 * (S + np.swapaxes(S, -1, -2))
            dist = _mahalanobis2(S, nu)
            if _overrides_pregate(ft):
                pg = [a for a, i in enumerate(rows_l) if ft.pregates(measurements[i])]
                if pg:
                    ok = np.asarray(ft.pregate_batch(X, [e.extent for e in ents],
                                                     [measurements[rows_l[a]] for a in pg],
                                                     sps[pg]), dtype=bool)
                    dist[pg] = np.where(ok, dist[pg], np.inf)
            # each (measurement, feature) pair belongs to exactly one group
            d2[np.ix_(rows, cols)] = dist
            bi = len(blocks)
            blocks.append(_Block(rows, cols, nu, np.ascontiguousarray(Hr),
                                 np.ascontiguousarray(Hf), S))
            a_l, b_l = (x.tolist() for x in np.nonzero(np.isfinite(dist)))
            where.update(zip(zip(rows[a_l].tolist(), cols[b_l].tolist()),
                             zip(itertools.repeat(bi), a_l, b_l)))
    gate = d2 <= threshold[:, None]
    near = gate | (d2 <= near_t[:, None])
    return Compatibility(tuple(measurements), tuple(features), d2, gate, threshold, near, near_t,
                         where, blocks)


def _mahalanobis2(S: Array, nu: Array) -> Array:
    """``nu^T S^-1 nu`` over leading axes (``S`` ``(..., k, k)`` symmetric positive
    definite, ``nu`` ``(..., k)``) through the Cholesky factor, in closed form for the
    common sizes 1 and 2; ``inf`` where ``S`` is not positive definite."""
    k = nu.shape[-1]
    with np.errstate(invalid="ignore", divide="ignore"):
        if k == 1:
            a = S[..., 0, 0]
            out = nu[..., 0] ** 2 / a
            return np.where(a > 0, out, np.inf)
        if k == 2:
            a, b, c = S[..., 0, 0], S[..., 1, 0], S[..., 1, 1]
            l00 = np.sqrt(a)
            l10 = b / l00
            e = c - l10 * l10
            y0 = nu[..., 0] / l00
            y1 = (nu[..., 1] - l10 * y0) / np.sqrt(e)
            return np.where((a > 0) & (e > 0), y0 * y0 + y1 * y1, np.inf)
    return mahalanobis_squared_many(S, nu)[0]


# ---------------------------------------------------------------------------------------
# joint compatibility
# ---------------------------------------------------------------------------------------
class JointCompatibility:
    """Joint NIS of hypotheses built by appending pairings, one Cholesky block at a time.

    All the candidate pairings ``q = 0..N-1`` (measurement ``i_q``, candidate column
    ``j_q``) are stacked once: their innovations ``nu`` ``(K,)`` and Jacobians over the
    reduced columns (robot pose and the features involved), hence ``S_all = H P H^T +
    diag(R)`` ``(K, K)``, whose blocks are the individual covariances ``S_qq`` and the
    cross-covariances ``S_qq' = H_q P H_q'^T`` between pairings.

    A hypothesis is a stack of pairings with stacked size ``M``. With ``S_H = L L^T`` the
    state keeps ``y = L^-1 nu_H`` ``(M,)`` (so ``D2_H = |y|^2``) and
    ``G = L^-1 S_all[H, :]`` ``(M, K)``. Appending pairing ``q`` with rows ``s:s+k``:

        W = G[:, s:s+k]                 (= L^-1 S_H,q, the new off-diagonal block L_21^T)
        L_22 L_22^T = S_qq - W^T W      (Schur complement)
        y_q = L_22^-1 (nu_q - W^T y)
        D2_{H+q} = D2_H + |y_q|^2
        G_q = L_22^-1 (S_all[q, :] - W^T G)

    so a test costs O(M k) and an accepted append O(M k K): the joint NIS is never
    recomputed from scratch (Neira & Tardos 2001, section 3, equations of the joint
    compatibility test; the incremental form of their implementation).

    Args:
        ekf: the filter (state covariance and linearization point).
        compat: individual compatibility of the batch.
        pairs: the candidate pairings as ``(measurement index, candidate column)``.
        chi2: quantiles of the joint test.
    """

    def __init__(
        self,
        ekf: FilterReader,
        compat: Compatibility,
        pairs: Sequence[tuple[int, int]],
        chi2: ChiSquareTable,
    ):
        self.compat = compat
        self.pairs = [(int(i), int(j)) for i, j in pairs]
        self.index = {p: q for q, p in enumerate(self.pairs)}
        N = len(self.pairs)
        # reduced columns: the robot then every feature used by some pairing
        col_of: dict[int, int] = {}
        cols = [np.arange(3)]
        width = 3
        for _, j in self.pairs:
            e = compat.features[j]
            if e.id not in col_of:
                col_of[e.id] = width
                cols.append(np.arange(e.offset, e.offset + e.dim))
                width += e.dim
        ccols = np.concatenate(cols)
        sizes = np.array([compat.measurements[i].dim for i, _ in self.pairs], dtype=np.intp)
        starts = np.concatenate([[0], np.cumsum(sizes)]).astype(np.intp)
        K = int(starts[-1])
        H = np.zeros((K, width))
        nu = np.zeros(K)
        Rb = np.zeros((K, K))
        for q, (i, j) in enumerate(self.pairs):
            v, Hr, Hf, _ = compat.pair(i, j)
            s, k = int(starts[q]), int(sizes[q])
            c = col_of[compat.features[j].id]
            H[s : s + k, :3] = Hr
            H[s : s + k, c : c + Hf.shape[1]] = Hf
            nu[s : s + k] = v
            Rb[s : s + k, s : s + k] = compat.measurements[i].R
        S_all = H @ ekf.state.cov_block(ccols) @ H.T + Rb
        self.S_all = symmetrized(S_all)
        self.nu = nu
        self.starts = starts
        self.sizes = sizes
        self.n_pairs = N
        # the largest hypothesis pairs each measurement once
        mdims = {i: compat.measurements[i].dim for i, _ in self.pairs}
        Mmax = int(sum(mdims.values()))
        self._L = np.zeros((Mmax, Mmax))
        self._G = np.zeros((Mmax, K))
        self._y = np.zeros(Mmax)
        self._stack: list[tuple[int, int, float]] = []  # (pairing, M before, nis before)
        self.M = 0
        self.nis = 0.0
        self._chi2 = chi2.upto(Mmax)
        self._chi2_table = chi2

    # ---- hypothesis stack ------------------------------------------------------------
    @property
    def hypothesis(self) -> list[int]:
        """Pairing indices of the current hypothesis, in the order appended."""
        return [q for q, _, _ in self._stack]

    @property
    def depth(self) -> int:
        return len(self._stack)

    @property
    def L(self) -> Array:
        """Cholesky factor ``(M, M)`` of the current joint innovation covariance (a copy)."""
        return cast(Array, self._L[: self.M, : self.M].copy())

    def S(self, hypothesis: Sequence[int] | None = None) -> Array:
        """Joint innovation covariance ``(M, M)`` of a hypothesis (default: the current)."""
        rows = self._rows(self.hypothesis if hypothesis is None else hypothesis)
        return self.S_all[np.ix_(rows, rows)]

    def innovation(self, hypothesis: Sequence[int] | None = None) -> Array:
        """Stacked innovation ``(M,)`` of a hypothesis (default: the current)."""
        return self.nu[self._rows(self.hypothesis if hypothesis is None else hypothesis)]

    def rows(self, hyp: Sequence[int]) -> NDArray[np.intp]:
        """Rows of ``S_all`` and ``nu`` stacked by the hypothesis ``hyp`` (pairing indices)."""
        return self._rows(hyp)

    def _rows(self, hyp: Sequence[int]) -> NDArray[np.intp]:
        parts = [np.arange(self.starts[q], self.starts[q] + self.sizes[q]) for q in hyp]
        return np.concatenate(parts) if parts else np.zeros(0, dtype=np.intp)

    def threshold(self, dof: int) -> float:
        """Chi-square gate of the joint test for ``dof`` stacked rows."""
        if dof < self._chi2.size:
            return float(self._chi2[dof])
        return self._chi2_table(dof)

    def extend(self, q: int) -> tuple[float, Array, Array, Array] | None:
        """The joint NIS of the current hypothesis with pairing ``q`` appended, without
        appending it; also the blocks needed to append. ``None`` when the Schur complement
        is not positive definite (numerically dependent pairings)."""
        s = int(self.starts[q])
        k = int(self.sizes[q])
        M = self.M
        W = self._G[:M, s : s + k]
        T = self.S_all[s : s + k, s : s + k] - W.T @ W
        r = self.nu[s : s + k] - W.T @ self._y[:M]
        L22 = _small_cholesky(T)
        if L22 is None:
            return None
        z = _forward(L22, r)
        return self.nis + float(z @ z), W, L22, z

    def push(self, q: int, test: bool = True) -> bool:
        """Append pairing ``q`` when the extended hypothesis passes the joint chi-square test
        (always with ``test=False``); returns whether it was appended."""
        ext = self.extend(q)
        if ext is None:
            return False
        nis, W, L22, z = ext
        M, k = self.M, int(self.sizes[q])
        if test and nis > self._chi2[M + k]:
            return False
        s = int(self.starts[q])
        self._L[M : M + k, :M] = W.T
        self._L[M : M + k, M : M + k] = L22
        self._y[M : M + k] = z
        B = self.S_all[s : s + k] - W.T @ self._G[:M]
        self._G[M : M + k] = _forward(L22, B)
        self._stack.append((q, M, self.nis))
        self.M = M + k
        self.nis = nis
        return True

    def pop(self) -> int:
        """Remove the last appended pairing; returns its index."""
        q, M, nis = self._stack.pop()
        self.M = M
        self.nis = nis
        return q

    def reset(self) -> None:
        self._stack.clear()
        self.M = 0
        self.nis = 0.0

    def pairings(self, hypothesis: Sequence[int] | None = None) -> tuple[Pairing, ...]:
        """The :class:`Pairing` objects of a hypothesis, in measurement order."""
        hyp = self.hypothesis if hypothesis is None else hypothesis
        out = sorted((self.pairs[q] for q in hyp), key=lambda p: p[0])
        return tuple(
            Pairing(self.compat.measurements[i], self.compat.features[j].id) for i, j in out
        )


def _small_cholesky(T: Array) -> Array | None:
    """Lower Cholesky factor of a small SPD matrix ``(k, k)``, or ``None`` if not PD."""
    k = T.shape[0]
    if k == 1:
        a = float(T[0, 0])
        return np.array([[math.sqrt(a)]]) if a > 0.0 else None
    if k == 2:
        a, b, c = float(T[0, 0]), float(T[1, 0]), float(T[1, 1])
        if a <= 0.0:
            return None
        l00 = math.sqrt(a)
        l10 = b / l00
        e = c - l10 * l10
        if e <= 0.0:
            return None
        return np.array([[l00, 0.0], [l10, math.sqrt(e)]])
    try:
        return cast(Array, cholesky(symmetrized(T), lower=True, check_finite=False))
    except np.linalg.LinAlgError:
        return None


def _forward(L: Array, r: Array) -> Array:
    """``L^-1 r`` for a small lower-triangular ``L`` ``(k, k)`` and ``r`` ``(k,)`` or
    ``(k, n)``, by forward substitution over the ``k`` rows (vectorized over columns)."""
    k = L.shape[0]
    if k == 1:
        return cast(Array, r / L[0, 0])
    out = np.empty(r.shape)
    for a in range(k):
        acc = r[a] - L[a, :a] @ out[:a] if a else r[a]
        out[a] = acc / L[a, a]
    return out


def _association_linearization(ekf: FilterReader, pairings: Sequence[Pairing]) -> Linearized:
    """:func:`~cmlkernel.ekf.linearize_pairings` at the points of
    :func:`jacobian_points` (the truth for ``ideal``, else the current estimate)."""
    from cmlkernel.ekf import Linearization, linearize_pairings

    if ekf.linearization is Linearization.IDEAL:
        return ekf.linearize(pairings)
    return linearize_pairings(ekf.state, pairings, None)


def joint_nis(ekf: FilterReader, pairings: Sequence[Pairing]) -> tuple[float, int]:
    """Joint NIS ``nu^T S^-1 nu`` and its dof for ``pairings``, computed directly through
    the EKF's linearization (at the points of :func:`jacobian_points`) and
    :meth:`Ekf.innovation_cov` (one Cholesky of the full stacked ``S``). The
    reference for :class:`JointCompatibility`."""
    if not pairings:
        return 0.0, 0
    lin = _association_linearization(ekf, pairings)
    S = ekf.innovation_cov(lin)
    d2 = mahalanobis_squared(S, lin.nu)
    if d2 is None:
        raise CovarianceError(
            f"joint innovation covariance of {len(pairings)} pairing(s) is not positive definite")
    return d2, int(lin.nu.size)


# ---------------------------------------------------------------------------------------
# shared by the associators
# ---------------------------------------------------------------------------------------
def gated_pairs(compat: Compatibility) -> list[tuple[int, int]]:
    """Every ``(measurement, candidate column)`` pair inside the new-feature gate (which
    contains the individually compatible pairs), by row."""
    return [(int(i), int(j)) for i, j in np.argwhere(compat.near)]


def hypothesis_from(
    compat: Compatibility,
    jc: JointCompatibility,
    chosen: Sequence[int],
    nodes: int,
    budget_hit: bool = False,
    fallback: str | None = None,
) -> Hypothesis:
    """Assemble a :class:`Hypothesis` from the pairing indices ``chosen`` of ``jc``.

    The joint NIS is that of ``chosen`` (``jc`` is left holding it). An unpaired
    measurement is ``gated`` when some pairing of it inside the new-feature gate stays
    there once conditioned on ``chosen``: the joint-NIS increment it would add (its squared
    Mahalanobis distance given the other pairings) is at most ``compat.near_threshold``.
    """
    jc.reset()
    for q in chosen:
        jc.push(q, test=False)
    paired = {jc.pairs[q][0] for q in chosen}
    unpaired = tuple(i for i in range(len(compat.measurements)) if i not in paired)
    gated = set()
    for i in unpaired:
        for j in np.flatnonzero(compat.near[i]):
            ext = jc.extend(jc.index[(i, int(j))])
            if ext is None or ext[0] - jc.nis <= compat.near_threshold[i]:
                gated.add(i)
                break
    return Hypothesis(jc.pairings(), unpaired, frozenset(gated), float(jc.nis), int(jc.M),
                      int(nodes), budget_hit, fallback)
