"""Map Joining: two stochastic maps into one (Tardos, Neira, Newman & Leonard 2002).

A local map ``B`` is built in its own base frame, which is the robot's pose at the end of
the map ``A`` before it: ``A``'s robot entity *is* the transformation from ``A``'s base to
``B``'s. The two maps share no measurement, so they are independent, and the joined map in
``A``'s base is a function of both,

    x_R = x_{A,R} (+) x_{B,R},     x_F = x_{A,F} (A's features),
    x_F' = x_{A,R} (+) x_{B,F} (B's features, through their type's ``to_parent``),

with covariance ``J_A P_A J_A^T + J_B P_B J_B^T``; the cross-covariances between the two
maps' features come out of the shared ``x_{A,R}``. Features both maps hold are then found
by joint compatibility between the maps (a JCBB search whose "measurements" are ``B``'s
features, each paired with at most one of ``A``'s: the innovation is the state difference
``x_{A,i} - x_{B,j}``, angles wrapped), and each shared pair is fused by the exact
constraint ``x_{A,i} = x_{B,j}`` -- one EKF update with zero noise -- after which ``B``'s
copy equals ``A``'s and is marginalized out. A join that closes a loop (pairings of
features whose relative uncertainty spans several feature spacings) moves ``x_{A,R}`` far
from where ``J`` was evaluated; its fusion is then iterated over both maps' states (an
iterated EKF, :func:`_relinearized`).

Both maps hold only the robot and features (trajectory states and parameters do not cross
a local-map boundary). Each map's entities keep their ids, so a joined map's feature ids
are those of the local map in which the feature was first made.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray
from scipy import sparse
from scipy.linalg import LinAlgError, cholesky, solve_triangular
from scipy.spatial import cKDTree

from cmlkernel import geometry as geo
from cmlkernel.consistency import chi2_bound
from cmlkernel.ekf import Ekf, Linearized
from cmlkernel.errors import CmlError
from cmlkernel.linalg import mahalanobis_squared_many, symmetrized
from cmlkernel.state import ROBOT_ID, Entity, EntityKind, State

Array = NDArray[np.float64]

#: a between-maps search stops after this many interpretation-tree nodes (best found kept)
NODE_BUDGET = 3_000
#: searches for shared features per join (each after fusing what the one before found)
PASSES = 8
#: iterations of a loop closure's relinearized fusion (:func:`_relinearized`)
RELINEARIZE = 2
#: pairings with uncertain features (a loop) a hypothesis must hold to keep them
MIN_LOOP_PAIRINGS = 3
#: uncertain levels (a loop) one search takes, the most voted first; the rest wait for
#: the next pass, which the fused pairings have made more certain
LOOP_LEVELS = 40
#: ``Entity.info`` key of a feature that may duplicate one of its own map's: it takes
#: part in the next join's search on the other map's side
PENDING = "join_pending"


@dataclass
class JoinStats:
    """What one join did: the features fused as shared, the search's nodes and whether
    its budget ran out, and its wall and CPU time (ms)."""

    shared: int
    nodes: int
    budget_hit: bool
    ms: float
    cpu_ms: float = 0.0


@lru_cache(maxsize=4096)
def _gate(dof: int, probability: float) -> float:
    return cast(float, chi2_bound(dof, probability))


def _check_map(s: State, name: str) -> None:
    other = [e for e in s if e.kind not in (EntityKind.ROBOT, EntityKind.FEATURE)]
    if other:
        raise CmlError(f"map joining: {name} holds {other[0].kind.value} entities; only the "
                       "robot and features cross a local-map boundary")


def stack(a: State, b: State) -> tuple[State, list[int], list[int]]:
    """The joined map of ``a`` and ``b`` (base of ``b`` = robot of ``a``) before fusion.

    Returns the joined state (robot, ``a``'s features, ``b``'s features in ``a``'s base)
    and the feature ids from ``a`` and from ``b``.
    """
    joined, ids_a, ids_b, _ = _stack(a, b)
    return joined, ids_a, ids_b


def _stack(a: State, b: State, keep_base: bool = False,
           prior: tuple[Array, Array] | None = None
           ) -> tuple[State, list[int], list[int], int | None]:
    """:func:`stack`, optionally keeping ``b``'s base (``a``'s robot) as a pose entity
    after the features (its id returned; the joined function is then invertible), and
    with ``prior``, the means ``(x_a, x_b)`` of the maps as they were estimated: the
    joined mean is then ``f(z) + J (z_0 - z)``, the prior's mean linearized at the means
    ``z`` of ``a`` and ``b`` (Gauss-Newton's linearization point), the covariance
    ``J P_0 J^T`` with ``J`` at ``z``."""
    _check_map(a, "the first map")
    _check_map(b, "the second map")
    nA, nB = a.n, b.n
    mB = nB - 3
    n = nA + mB + (3 if keep_base else 0)
    nF = nA + mB  # the features' end
    ra = a.robot.copy()
    r, ja, jb = geo.compose(ra, b.robot, jacobians=True)
    x = np.empty(n)
    x[:3] = r
    x[3:nA] = a.mean[3:]
    feats_b = b.features()
    # B's features in A's base: the pose Jacobians stacked (mB, 3), the state ones block-
    # diagonal (sparse), grouped by type for one batched call each
    Jp = np.zeros((mB, 3))
    blocks: list[Array] = [np.zeros((0, 0))] * len(feats_b)
    extents = []
    by_type: dict[str, list[int]] = {}
    for k, e in enumerate(feats_b):
        by_type.setdefault(e.ftype or "", []).append(k)
    for ks in by_type.values():
        ents = [feats_b[k] for k in ks]
        ft = ents[0].feature_type()
        X = np.stack([b.x(e.id) for e in ents])
        Xp, Jpose, Jx = ft.to_parent(ra, X)
        for k, e, xp, jp, jx in zip(ks, ents, Xp, Jpose, Jx, strict=True):
            o = e.offset - 3
            x[nA + o : nA + o + e.dim] = xp
            Jp[o : o + e.dim] = jp
            blocks[k] = jx
    for e in feats_b:
        extents.append(e.feature_type().extent_to_parent(ra, e.extent))
    P = np.empty((n, n))
    PA, PB = a.cov, b.cov
    FA, FB = slice(3, nA), slice(nA, nF)
    Par = PA[:3, :3]
    # A's part: J_A = [ja 0; 0 I; Jp 0] over (robot, A features)
    P[FA, FA] = PA[3:, 3:]
    P[:3, FA] = ja @ PA[:3, 3:]
    P[FB, FA] = Jp @ PA[:3, 3:]
    # B's part: J_B = [jb 0; 0 0; 0 Jx]; the two parts add on the rows both reach
    Jx = sparse.block_diag(blocks, format="csr") if blocks else sparse.csr_matrix((0, 0))
    PBrf = PB[:3, 3:]
    P[:3, :3] = ja @ Par @ ja.T + jb @ PB[:3, :3] @ jb.T
    P[FB, :3] = Jp @ Par @ ja.T + np.asarray(Jx @ (PBrf.T @ jb.T))
    JxPff = np.asarray(Jx @ PB[3:, 3:])
    P[FB, FB] = Jp @ Par @ Jp.T + np.asarray(Jx @ JxPff.T)
    P[FA, :3] = P[:3, FA].T
    P[FA, FB] = P[FB, FA].T
    P[:3, FB] = P[FB, :3].T
    P[FB, FB] = symmetrized(P[FB, FB])
    if prior is not None:
        dA = prior[0] - a.mean
        dB = prior[1] - b.mean
        dA[2], dB[2] = geo.wrap_angle(dA[2]), geo.wrap_angle(dB[2])
        for e in a.features():
            ang = [e.offset + k for k in e.angle_indices]
            dA[ang] = geo.wrap_angle(dA[ang])
        for e in feats_b:
            ang = [e.offset + k for k in e.angle_indices]
            dB[ang] = geo.wrap_angle(dB[ang])
        x[:3] += ja @ dA[:3] + jb @ dB[:3]
        x[FA] += dA[3:]
        x[FB] += Jp @ dA[:3] + np.asarray(Jx @ dB[3:])
    base_id = None
    if keep_base:
        # the base is A's robot: J rows [I 0] over A's part
        B = slice(nF, n)
        x[B] = ra if prior is None else ra + dA[:3]
        P[B, B] = Par
        P[B, :3] = Par @ ja.T
        P[B, FA] = PA[:3, 3:]
        P[B, FB] = Par @ Jp.T
        P[:nF, B] = P[B, :nF].T
    robot = Entity(ROBOT_ID, EntityKind.ROBOT, 3, 0, first_estimate=r.copy())
    ents = [robot]
    for e in a.features():
        ents.append(_moved(e, e.id, e.offset, e.extent))
    # maps of one run never share ids; maps built apart may: B's then get fresh ones
    taken = {e.id for e in ents}
    next_id = max(a.next_id, b.next_id)
    ids_b = []
    for e, ext in zip(feats_b, extents, strict=True):
        eid = e.id
        if eid in taken:
            eid, next_id = next_id, next_id + 1
        ents.append(_moved(e, eid, nA + e.offset - 3, ext))
        ids_b.append(eid)
    if keep_base:
        base_id, next_id = next_id, next_id + 1
        ents.append(Entity(base_id, EntityKind.POSE, 3, nF))
    joined = State.from_arrays(x, P, ents, next_id)
    joined.wrap_angles()
    return joined, [e.id for e in a.features()], ids_b, base_id


def marginal_map(s: State, ids: Sequence[int]) -> State:
    """The map of ``s``'s robot and the features ``ids`` alone, with their marginal
    covariance (a Gaussian's marginal: the other features dropped, nothing else
    changed); ids and entity data kept."""
    ents = [s.entity(ROBOT_ID)] + [s.entity(i) for i in ids]
    x, P = s.marginal([e.id for e in ents])
    out = []
    offset = 0
    for e in ents:
        out.append(_moved(e, e.id, offset, e.extent))
        offset += e.dim
    return State.from_arrays(x, P, out, s.next_id)


def _moved(e: Entity, eid: int, offset: int, extent: object) -> Entity:
    return Entity(eid, e.kind, e.dim, offset, ftype=e.ftype, type_instance=e.type_instance,
                  extent=extent, label=e.label,
                  created=e.created, first_estimate=e.first_estimate, info=dict(e.info))


def _difference(s: State, ea: Entity, eb: Entity) -> Array:
    """``x_a - x_b`` with the angle components wrapped."""
    d = s.x(ea.id) - s.x(eb.id)
    ang = list(ea.angle_indices)
    if ang:
        d[ang] = geo.wrap_angle(d[ang])
    return d


@dataclass
class SharedFeatures:
    """The between-maps hypothesis: ``pairs`` of ``(id in A, id in B)``, its joint NIS, the
    search's node count and whether its budget ran out."""

    pairs: list[tuple[int, int]]
    nis: float
    nodes: int
    budget_hit: bool
    #: B features whose only candidates were uncertain (a loop not yet closed) and that
    #: paired with none: they may be shared, and are searched again at the next join
    unresolved: list[int] = field(default_factory=list)
    #: pairings of uncertain features (a loop closed) among ``pairs``
    loop: int = 0


def shared_features(s: State, ids_a: Sequence[int], ids_b: Sequence[int],
                    probability: float = 0.99, node_budget: int = NODE_BUDGET) -> SharedFeatures:
    """Joint compatibility branch and bound between two maps' features in one state.

    Candidates of each ``B`` feature are the ``A`` features of its type within the
    Euclidean radius that bounds the individual gate (``sqrt(chi2) (sqrt(tr P_a) +
    sqrt(tr P_b))`` around its position, a k-d tree query), then the individual Mahalanobis
    test at ``probability``. Pairings that are certain where the maps meet (one candidate
    each way, the whole gate ``sqrt(chi2 tr S)`` within half the features' median
    spacing) are returned alone, to be fused first; otherwise the search
    (:func:`_order_levels` gives its order) maximizes the pairings, then the likelihood
    (joint NIS + ln det S), every node's hypothesis passing the joint test at
    ``probability``. A loop closure (pairings of uncertain features) of fewer than
    ``MIN_LOOP_PAIRINGS`` is dropped; the uncertain features left unpaired are reported
    as ``unresolved``.
    """
    ents_a = [s.entity(i) for i in ids_a]
    ents_b = [s.entity(i) for i in ids_b]
    if not ents_a or not ents_b:
        return SharedFeatures([], 0.0, 0, False)
    P = s.cov
    levels: list[tuple[Entity, list[Any], Array]] = []
    by_type: dict[str, list[Entity]] = {}
    for e in ents_a:
        by_type.setdefault(e.ftype or "", []).append(e)
    trees = {}
    spacing = []
    for ftype, group in by_type.items():
        ft = group[0].feature_type()
        pos = np.stack([ft.position(s.x(e.id), e.extent) for e in group])
        tr = np.array([np.trace(P[e.slice, e.slice]) for e in group])
        tree = cKDTree(pos)
        offsets = np.array([e.offset for e in group], dtype=np.intp)
        trees[ftype] = (tree, group, float(np.sqrt(tr.max())), pos, offsets)
        if len(group) > 1:
            spacing.append(tree.query(pos, k=2)[0][:, 1])
    for eb in ents_b:
        if eb.ftype not in trees:
            continue
        tree, group, sa, pos, offsets = trees[eb.ftype or ""]
        ft = eb.feature_type()
        g = _gate(eb.dim, probability)
        radius = np.sqrt(g) * (sa + np.sqrt(np.trace(P[eb.slice, eb.slice])))
        pos_b = ft.position(s.x(eb.id), eb.extent)
        ks = np.asarray(tree.query_ball_point(pos_b, radius), dtype=np.intp)
        if ks.size == 0:
            continue
        d2, trace, logdet = _individual(s, offsets[ks], eb)
        ok = np.flatnonzero(d2 <= g)
        if ok.size:
            # by likelihood, -2 ln p = d2 + ln det S: an uncertain feature is not the
            # better candidate for being Mahalanobis-near
            ok = ok[np.argsort(d2[ok] + logdet[ok], kind="stable")]
            cands = [(float(d2[o]), group[ks[o]], float(trace[o]), pos[ks[o]],
                      float(logdet[o])) for o in ok]
            levels.append((eb, cands, pos_b))
    radius = 0.5 * float(np.median(np.concatenate(spacing))) if spacing else 0.0
    # where the maps meet, a pairing both of whose features have no other candidate and
    # whose whole gate (sqrt(g tr S)) lies within half the spacing is certain: no other
    # feature can be the one (a looser bound pairs a feature that only one map holds with
    # a neighbour of the other map's, in later passes once the true pairings are fused).
    # Certain pairings are fused first, by the individual test alone (a joint test over
    # many such pairings of slightly overconfident maps refuses true ones), and the rest
    # searched once re-linearized
    uses = Counter(c[1].id for _, cs, _ in levels for c in cs)
    direct = [(cs[0][1].id, eb.id) for eb, cs, _ in levels
              if len(cs) == 1 and uses[cs[0][1].id] == 1
              and _gate(eb.dim, probability) * cs[0][2] <= radius * radius]
    if direct:
        return SharedFeatures(direct, 0.0, 0, False)
    loose = {eb.id for eb, cs, _ in levels if min(c[2] for c in cs) > radius * radius}
    levels = _order_levels(levels, radius)
    hyp = _search(s, [(eb, [(c[0], c[1]) for c in cs]) for eb, cs, _ in levels],
                  probability, node_budget)
    # a loop closure of one or two pairings is not verified by the joint test: those wait
    # for a later join that shares more of the loop
    n_loose = sum(1 for _, b in hyp.pairs if b in loose)
    if 0 < n_loose < MIN_LOOP_PAIRINGS:
        hyp.pairs = [(a, b) for a, b in hyp.pairs if b not in loose]
        n_loose = 0
    hyp.loop = n_loose
    paired = {b for _, b in hyp.pairs}
    hyp.unresolved = [b for b in loose if b not in paired]
    return hyp


def _individual(s: State, offsets: NDArray[np.intp],
                eb: Entity) -> tuple[Array, Array, Array]:
    """The individual test of ``eb`` against the features (of its type) at ``offsets``,
    batched: each pairing's squared Mahalanobis distance of ``x_a - x_b`` (angles
    wrapped) under ``S = P_aa + P_bb - P_ab - P_ba``, ``tr S`` and ``ln det S``, by
    Cholesky factors; a pairing whose ``S`` is not positive definite gets an infinite
    distance."""
    P, x = s.cov, s.mean
    dim = eb.dim
    ia = offsets[:, None] + np.arange(dim)  # (k, dim)
    ib = np.arange(eb.offset, eb.offset + dim)
    d = x[ia] - x[ib]
    ang = list(eb.angle_indices)
    if ang:
        d[:, ang] = geo.wrap_angle(d[:, ang])
    Sab = P[ia[:, :, None], ib[None, None, :]]
    S = P[ia[:, :, None], ia[:, None, :]] + P[np.ix_(ib, ib)] - Sab - Sab.transpose(0, 2, 1)
    trace = np.trace(S, axis1=1, axis2=2)
    d2, logdet = mahalanobis_squared_many(S, d)  # inf where not positive definite
    return d2, trace, np.nan_to_num(logdet, nan=0.0)


def _order_levels(levels: list[tuple[Entity, list[Any], Array]], radius: float,
                  reach: float | None = None) -> list[tuple[Entity, list[Any], Array]]:
    """The levels to search and their order, and the candidates' order within each level.

    Where the two maps meet, a feature's pairing is nearly certain (the relative uncertainty
    ``sqrt(tr S)`` under ``radius``, half the median spacing of the features): those
    levels come first, their candidates by likelihood. Elsewhere a loop closes with one
    drift that is locally a translation: each uncertain candidate proposes the shift
    ``p_A - p_B`` of its pairing, and a true pairing's shift is proposed again by the
    true candidates of the levels around it (within ``reach`` in B, ten ``radius`` by
    default), while a wrong one's is met only by chance. Each candidate's vote is the
    number of other levels within ``reach`` holding a candidate of the same shift (within
    ``radius``; one k-d tree over all shifts). The levels whose best candidate has at
    least ``MIN_LOOP_PAIRINGS`` votes, more than any other candidate of the level, are
    searched, the most voted first (at most ``LOOP_LEVELS`` of them, with their candidates
    of at least half the best's votes, the most voted first): the first dive then
    follows the consensus and pins the drift; the other uncertain levels are left to the
    next pass, by when the fused pairings have made them certain. Nearest neighbours
    alone would pair features that a drift of one spacing has swapped.
    """
    levels.sort(key=lambda lv: lv[1][0][2])
    if radius <= 0:
        return levels
    sure = [lv for lv in levels if lv[1][0][2] <= radius * radius]
    loose = [lv for lv in levels if lv[1][0][2] > radius * radius]
    if len(loose) < MIN_LOOP_PAIRINGS:
        return levels
    reach = 10.0 * radius if reach is None else reach
    counts = np.array([len(cs) for _, cs, _ in loose])
    owner = np.repeat(np.arange(len(loose)), counts)
    pa = np.concatenate([np.stack([c[3] for c in cs]) for _, cs, _ in loose])  # (C, 2)
    pb = np.stack([p for _, _, p in loose])  # (levels, 2)
    shift = pa - pb[owner]
    pairs = cKDTree(shift).query_pairs(radius, output_type="ndarray")
    i, j = pairs[:, 0], pairs[:, 1]
    keep = (owner[i] != owner[j]) & (np.hypot(*(pb[owner[i]] - pb[owner[j]]).T) <= reach)
    i, j = i[keep], j[keep]
    nl = len(loose)
    # distinct other levels agreeing with each candidate
    keys = np.unique(np.concatenate([i * nl + owner[j], j * nl + owner[i]]))
    votes = np.bincount(keys // nl, minlength=owner.size)
    start = np.concatenate([[0], np.cumsum(counts)])
    voted: list[tuple[int, tuple[Entity, list[Any], Array]]] = []
    for k, (eb, cs, p) in enumerate(loose):
        v = votes[start[k] : start[k + 1]]
        order = np.argsort(-v, kind="stable")
        top = int(v[order[0]])
        if top < MIN_LOOP_PAIRINGS or (len(order) > 1 and v[order[1]] >= top):
            continue
        keep_c = [cs[o] for o in order if v[o] >= max(MIN_LOOP_PAIRINGS, top / 2)]
        voted.append((top, (eb, keep_c, p)))
    if len(voted) < MIN_LOOP_PAIRINGS:
        return sure
    voted.sort(key=lambda tv: -tv[0])
    return sure + [lv for _, lv in voted[:LOOP_LEVELS]]


def _search(s: State, levels: list[tuple[Entity, list[tuple[float, Entity]]]],
            probability: float, node_budget: int) -> SharedFeatures:
    """Depth-first branch and bound (iterative) over ``levels``; each node extends the
    parent's Cholesky factor of the joint innovation covariance by one block."""
    P = s.cov
    L_max = len(levels)
    best: list[tuple[int, int]] = []
    best_nis = np.inf
    best_score = np.inf  # -2 ln p of the best hypothesis (its NIS + ln det S)
    nodes = 0
    budget_hit = False
    # the path: per level the chosen candidate (None: unpaired) with the factor state
    hyp_a: list[Entity] = []
    hyp_b: list[Entity] = []
    used: set[int] = set()
    L = np.zeros((0, 0))
    v = np.zeros(0)
    nis = 0.0
    logdet = 0.0
    idx_a: list[NDArray[np.intp]] = []
    idx_b: list[NDArray[np.intp]] = []
    frames: list[tuple[Array, Array, float, float]] = []  # factor state before each push

    def extend(ea: Entity, eb: Entity) -> tuple[Array, Array, float, float] | None:
        ia, ib = np.arange(ea.offset, ea.offset + ea.dim), np.arange(eb.offset, eb.offset + eb.dim)
        d = _difference(s, ea, eb)
        Sqq = (P[np.ix_(ia, ia)] + P[np.ix_(ib, ib)] - P[np.ix_(ia, ib)] - P[np.ix_(ib, ia)])
        m = L.shape[0]
        if m:
            ha = np.concatenate(idx_a)  # the hypothesis' state indices (A side, B side)
            hb = np.concatenate(idx_b)
            B = (P[np.ix_(ia, ha)] - P[np.ix_(ia, hb)] - P[np.ix_(ib, ha)] + P[np.ix_(ib, hb)])
            L21 = solve_triangular(L, B.T, lower=True, check_finite=False).T
            C = Sqq - L21 @ L21.T
            r = d - L21 @ v
        else:
            L21 = np.zeros((ea.dim, 0))
            C, r = Sqq, d
        try:
            L22 = cholesky(symmetrized(C), lower=True, check_finite=False)
        except LinAlgError:
            return None
        v2 = solve_triangular(L22, r, lower=True, check_finite=False)
        new_nis = nis + float(v2 @ v2)
        if new_nis > _gate(m + ea.dim, probability):
            return None
        Ln = np.zeros((m + ea.dim, m + ea.dim))
        Ln[:m, :m] = L
        Ln[m:, :m] = L21
        Ln[m:, m:] = L22
        return Ln, np.concatenate([v, v2]), new_nis, logdet + 2.0 * float(
            np.sum(np.log(np.diag(L22))))

    # explicit stack: (level, next candidate index to try; len(cands) = the star branch)
    stack: list[list[int]] = [[0, 0]]
    while stack:
        level, choice = stack[-1]
        paired = len(idx_a)
        if level == L_max:
            # the most pairings, then the most likely (NIS + ln det S: between hypotheses
            # of one size, the NIS alone favours pairing uncertain features)
            if paired > len(best) or (paired == len(best) and nis + logdet < best_score):
                best = [(a.id, b.id) for a, b in zip(hyp_a, hyp_b, strict=True)
                        if a is not None]
                best_nis = nis
                best_score = nis + logdet
            stack.pop()
            _undo = True
        else:
            _undo = False
            cands = levels[level][1]
            # bound: even pairing every remaining level cannot beat the best
            reach = paired + (L_max - level)
            if reach < len(best) or (reach == len(best) and nis >= best_nis):
                stack.pop()
                _undo = True
            elif choice <= len(cands):
                stack[-1][1] += 1
                nodes += 1
                if nodes > node_budget:
                    # every node's hypothesis passed the joint test: the path so far is
                    # one too, kept if it pairs more than the best leaf reached
                    budget_hit = True
                    path = [(a.id, b.id) for a, b in zip(hyp_a, hyp_b, strict=True)
                            if a is not None]
                    if len(path) > len(best):
                        best, best_nis = path, nis
                    break
                if choice == len(cands):  # star branch: this level unpaired
                    stack.append([level + 1, 0])
                    frames.append((L, v, nis, logdet))
                    hyp_a.append(None)  # type: ignore[arg-type]
                    hyp_b.append(None)  # type: ignore[arg-type]
                    continue
                eb = levels[level][0]
                ea = cands[choice][1]
                if ea.id in used:
                    continue
                ext = extend(ea, eb)
                if ext is None:
                    continue
                frames.append((L, v, nis, logdet))
                L, v, nis, logdet = ext
                hyp_a.append(ea)
                hyp_b.append(eb)
                used.add(ea.id)
                idx_a.append(np.arange(ea.offset, ea.offset + ea.dim))
                idx_b.append(np.arange(eb.offset, eb.offset + eb.dim))
                stack.append([level + 1, 0])
                continue
            else:
                stack.pop()
                _undo = True
        if _undo and stack:
            # leave the level just finished: restore its parent's factor state
            L, v, nis, logdet = frames.pop()
            a = hyp_a.pop()
            hyp_b.pop()
            if a is not None:
                used.discard(a.id)
                idx_a.pop()
                idx_b.pop()
    return SharedFeatures(best, float(best_nis) if best else 0.0, nodes, budget_hit)


def fuse(s: State, pairs: Sequence[tuple[int, int]], remove: bool = True) -> None:
    """Impose ``x_a = x_b`` for each pair ``(a, b)`` (one joint EKF update with zero
    noise), then (with ``remove``) marginalize the ``b`` copies out; ``a`` keeps its id,
    and its label when it has one."""
    if not pairs:
        return
    order: dict[int, int] = {}
    col_parts = []
    width = 0
    for a, b in pairs:
        for eid in (a, b):
            e = s.entity(eid)
            order[eid] = width
            col_parts.append(np.arange(e.offset, e.offset + e.dim))
            width += e.dim
    M = sum(s.entity(a).dim for a, _ in pairs)
    H = np.zeros((M, width))
    nu = np.zeros(M)
    rows = []
    r = 0
    for a, b in pairs:
        ea, eb = s.entity(a), s.entity(b)
        d = ea.dim
        H[r : r + d, order[a] : order[a] + d] = np.eye(d)
        H[r : r + d, order[b] : order[b] + d] = -np.eye(d)
        nu[r : r + d] = -_difference(s, ea, eb)  # z = 0, h(x) = x_a - x_b
        rows.append(slice(r, r + d))
        r += d
    lin = Linearized(nu, H, np.concatenate(col_parts), np.zeros((M, M)), rows)
    Ekf(s).update_linearized(lin)
    for a, b in pairs:
        ea, eb = s.entity(a), s.entity(b)
        if ea.label is None:
            ea.label = eb.label
        ea.info["observations"] = ea.info.get("observations", 0) + eb.info.get("observations", 0)
    if remove:
        s.remove(*(b for _, b in pairs))


def join(a: State, b: State, probability: float = 0.99,
         node_budget: int = NODE_BUDGET) -> tuple[State, JoinStats]:
    """Join map ``b`` (base: ``a``'s robot pose) into map ``a``: stack both with their
    cross-covariances, find the shared features by JCBB between the maps, fuse them.

    Features of either map that an earlier join left unresolved (uncertain candidates, too
    few to close a loop; ``Entity.info[PENDING]``) are then searched against the rest of
    the joined map; whatever stays unresolved is marked for the next join.

    A loop closed between the maps moves ``b``'s base far from the estimate that ``b``'s
    features were brought to ``a``'s frame with (the joined function's Jacobians), an
    error that grows with the heading correction and the lever arm: the fusion is then
    relinearized (:func:`_relinearized`), and the features left are searched again.
    """
    t0, c0 = time.perf_counter(), time.process_time()
    s, ids_a, ids_b, base = _stack(a, b, keep_base=True)
    assert base is not None
    pending = [i for i in (*ids_a, *ids_b) if s.entity(i).info.pop(PENDING, False)]
    stats = JoinStats(0, 0, False, 0.0)
    fused: list[tuple[int, int]] = []
    unresolved, loop = _resolve(s, ids_a, ids_b, probability, node_budget, stats, fused)
    if loop:
        s = _relinearized(a, b, s, ids_b, base, fused)
        gone = {y for _, y in fused}
        kept = {x for x, _ in fused}
        unresolved, _ = _resolve(s, [i for i in ids_a if i not in kept],
                                 [i for i in ids_b if i not in gone], probability,
                                 node_budget, stats, fused)
    gone = {y for _, y in fused}
    pending = [i for i in pending if i not in gone]
    if pending:
        waiting = set(pending)
        rest = [e.id for e in s.features() if e.id not in waiting and e.id not in gone]
        more, _ = _resolve(s, rest, pending, probability, node_budget, stats, fused)
        unresolved += more
    s.remove(*{y for _, y in fused}, base)
    for i in unresolved:
        if i in s:
            s.entity(i).info[PENDING] = True
    stats.ms = (time.perf_counter() - t0) * 1e3
    stats.cpu_ms = (time.process_time() - c0) * 1e3
    return s, stats


def _relinearized(a: State, b: State, s: State, ids_b: list[int], base: int,
                  pairs: list[tuple[int, int]], iterations: int = RELINEARIZE) -> State:
    """The fusion of ``pairs`` in the joined map of ``a`` and ``b``, relinearized.

    ``s`` is the joined map (its base kept as the pose ``base``) after an EKF fusion of
    ``pairs`` linearized at the maps' estimates ``z_0``. The joined function ``f`` is
    invertible with the base kept: ``z = f^-1(s)`` gives both maps' means at the fused
    estimate (``a``: the base and its features; ``b``: its robot and features brought back
    into its own base). Each iteration (iterated EKF, a Gauss-Newton step on the prior
    ``N(z_0, P_0)`` under the exact constraints) re-stacks the maps at ``z`` with the
    prior's mean ``f(z) + J (z_0 - z)`` and covariance ``J P_0 J^T`` and fuses every pair
    again. Without a loop, or in a linear-Gaussian world, ``z`` is ``z_0`` and nothing
    changes."""
    feats_b = b.features()
    za, zb = a.mean.copy(), b.mean.copy()
    for _ in range(iterations):
        # z = f^-1(s): the means of both maps at the fused estimate
        pose = s.x(base).copy()
        inv = geo.inverse(pose)
        xa = za.copy()
        xa[:3] = pose
        xa[3:] = s.mean[3 : a.n]
        xb = zb.copy()
        xb[:3] = geo.compose(inv, s.robot)
        by_type: dict[str, list[int]] = {}
        for k, e in enumerate(feats_b):
            by_type.setdefault(e.ftype or "", []).append(k)
        for ks in by_type.values():
            X = np.stack([s.x(ids_b[k]) for k in ks])
            Xc, _, _ = feats_b[ks[0]].feature_type().to_parent(inv, X)
            for k, xc in zip(ks, Xc, strict=True):
                e = feats_b[k]
                xb[e.slice] = xc
        ak = State.from_arrays(xa, a.cov, [_moved(e, e.id, e.offset, e.extent) for e in a],
                               a.next_id)
        bk = State.from_arrays(xb, b.cov, [_moved(e, e.id, e.offset, e.extent) for e in b],
                               b.next_id)
        s, _, _, _ = _stack(ak, bk, keep_base=True, prior=(za, zb))
        fuse(s, pairs, remove=False)
    return s


def _resolve(s: State, ids_a: list[int], ids_b: list[int], probability: float,
             node_budget: int, stats: JoinStats,
             fused: list[tuple[int, int]]) -> tuple[list[int], bool]:
    """Find and fuse the features ``ids_b`` share with ``ids_a``, searching again after
    each fusion (which re-linearizes the rest) until nothing more pairs; the ``b`` copies
    stay in ``s`` (the pairs are appended to ``fused``). Returns the ``ids_b`` left
    unresolved and whether a loop closed (pairings of uncertain features)."""
    unresolved: list[int] = []
    loop = False
    for _ in range(PASSES):
        hyp = shared_features(s, ids_a, ids_b, probability, node_budget)
        stats.nodes += hyp.nodes
        stats.budget_hit |= hyp.budget_hit
        unresolved = hyp.unresolved
        if not hyp.pairs:
            break
        fuse(s, hyp.pairs, remove=False)
        fused.extend(hyp.pairs)
        loop |= hyp.loop > 0
        stats.shared += len(hyp.pairs)
        done_a = {a_ for a_, _ in hyp.pairs}
        done_b = {b_ for _, b_ in hyp.pairs}
        ids_a = [i for i in ids_a if i not in done_a]
        ids_b = [i for i in ids_b if i not in done_b]
    return unresolved, loop
