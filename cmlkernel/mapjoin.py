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
copy equals ``A``'s and is marginalized out.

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
from cmlkernel.linalg import symmetrized, whitened
from cmlkernel.state import ROBOT_ID, Entity, EntityKind, State

Array = NDArray[np.float64]

#: a between-maps search stops after this many interpretation-tree nodes (best found kept)
NODE_BUDGET = 3_000
#: searches for shared features per join (each after fusing what the one before found)
PASSES = 4
#: pairings with uncertain features (a loop) a hypothesis must hold to keep them
MIN_LOOP_PAIRINGS = 3
#: rigid transforms sampled for the consensus order of a loop's candidates
CONSENSUS_SAMPLES = 400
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
    _check_map(a, "the first map")
    _check_map(b, "the second map")
    nA, nB = a.n, b.n
    mB = nB - 3
    n = nA + mB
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
    FA, FB = slice(3, nA), slice(nA, n)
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
    joined = State.from_arrays(x, P, ents, next_id)
    joined.wrap_angles()
    return joined, [e.id for e in a.features()], ids_b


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


def shared_features(s: State, ids_a: Sequence[int], ids_b: Sequence[int],
                    probability: float = 0.99, node_budget: int = NODE_BUDGET) -> SharedFeatures:
    """Joint compatibility branch and bound between two maps' features in one state.

    Candidates of each ``B`` feature are the ``A`` features of its type within the
    Euclidean radius that bounds the individual gate (``sqrt(chi2) (sqrt(tr P_a) +
    sqrt(tr P_b))`` around its position, a k-d tree query), then the individual Mahalanobis
    test at ``probability``. Pairings that are certain where the maps meet (one candidate
    each way, relative uncertainty under half the features' median spacing) are returned
    alone, to be fused first; otherwise the search (:func:`_order_levels` gives its order)
    maximizes the pairings, then the likelihood (joint NIS + ln det S), every node's
    hypothesis passing the joint test at ``probability``. A loop closure (pairings of
    uncertain features) of fewer than ``MIN_LOOP_PAIRINGS`` is dropped; the uncertain
    features left unpaired are reported as ``unresolved``.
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
        trees[ftype] = (tree, group, float(np.sqrt(tr.max())))
        if len(group) > 1:
            spacing.append(tree.query(pos, k=2)[0][:, 1])
    for eb in ents_b:
        if eb.ftype not in trees:
            continue
        tree, group, sa = trees[eb.ftype or ""]
        ft = eb.feature_type()
        g = _gate(eb.dim, probability)
        radius = np.sqrt(g) * (sa + np.sqrt(np.trace(P[eb.slice, eb.slice])))
        cands = []
        for k in tree.query_ball_point(ft.position(s.x(eb.id), eb.extent), radius):
            ea = group[k]
            d = _difference(s, ea, eb)
            S = (P[ea.slice, ea.slice] + P[eb.slice, eb.slice] - P[ea.slice, eb.slice]
                 - P[eb.slice, ea.slice])
            w = whitened(S, d)
            if w is None:
                continue
            L, v = w
            d2 = float(v @ v)
            if d2 <= g:
                pos_a = ft.position(s.x(ea.id), ea.extent)
                cands.append((d2, ea, float(np.trace(S)), pos_a,
                              2.0 * float(np.sum(np.log(np.diag(L))))))
        if cands:
            # by likelihood, -2 ln p = d2 + ln det S: an uncertain feature is not the
            # better candidate for being Mahalanobis-near
            cands.sort(key=lambda c: c[0] + c[4])
            levels.append((eb, cands, ft.position(s.x(eb.id), eb.extent)))
    radius = 0.5 * float(np.median(np.concatenate(spacing))) if spacing else 0.0
    # where the maps meet, a pairing both of whose features have no other candidate and
    # whose relative uncertainty is under half the spacing is certain: fused first, by
    # the individual test alone (a joint test over many such pairings of slightly
    # overconfident maps refuses true ones), and the rest searched once re-linearized
    uses = Counter(c[1].id for _, cs, _ in levels for c in cs)
    direct = [(cs[0][1].id, eb.id) for eb, cs, _ in levels
              if len(cs) == 1 and uses[cs[0][1].id] == 1 and cs[0][2] <= radius * radius]
    if direct:
        return SharedFeatures(direct, 0.0, 0, False)
    levels = _order_levels(levels, radius)
    hyp = _search(s, [(eb, [(c[0], c[1]) for c in cs]) for eb, cs, _ in levels],
                  probability, node_budget)
    # a loop closure of one or two pairings is not verified by the joint test: those wait
    # for a later join that shares more of the loop
    loose = {eb.id for eb, cs, _ in levels if min(c[2] for c in cs) > radius * radius}
    n_loose = sum(1 for _, b in hyp.pairs if b in loose)
    if 0 < n_loose < MIN_LOOP_PAIRINGS:
        hyp.pairs = [(a, b) for a, b in hyp.pairs if b not in loose]
    paired = {b for _, b in hyp.pairs}
    hyp.unresolved = [b for b in loose if b not in paired]
    return hyp


def _order_levels(levels: list[tuple[Entity, list[Any], Array]], radius: float,
                  samples: int = CONSENSUS_SAMPLES) -> list[tuple[Entity, list[Any], Array]]:
    """The search order: levels, and the candidates within each level.

    Where the two maps meet, a feature's pairing is certain (the relative uncertainty
    ``sqrt(tr S)`` under ``radius``, half the median spacing of the features): those
    levels come first. Elsewhere a loop closes with one rigid drift: the true pairings'
    positions agree with one rotation and translation of B's estimates onto A's, while
    wrong ones scatter. A consensus transform is sampled (two uncertain levels and one
    candidate each give a rigid transform; the one under which most levels have a
    candidate within ``radius`` wins, ``samples`` draws from a fixed seed), each
    uncertain level's candidates are ordered by their residual under it, and the levels
    it explains come next. The first dive of the search then follows the consensus,
    which pins the drift before the other uncertain levels are tried; nearest neighbours
    alone would pair features that a drift of one spacing has swapped.
    """
    levels.sort(key=lambda lv: lv[1][0][2])
    if radius <= 0:
        return levels
    sure = [lv for lv in levels if lv[1][0][2] <= radius * radius]
    loose = [lv for lv in levels if lv[1][0][2] > radius * radius]
    if len(loose) < MIN_LOOP_PAIRINGS:
        return levels
    pa = np.concatenate([np.stack([c[3] for c in cs]) for _, cs, _ in loose])  # (C, 2)
    owner = np.concatenate([np.full(len(cs), k) for k, (_, cs, _) in enumerate(loose)])
    pb = np.stack([p for _, _, p in loose])[owner]  # (C, 2), each candidate's B position
    rng = np.random.default_rng(0)
    best_votes, best = 0, (np.eye(2), np.zeros(2))
    for _ in range(samples):
        i, j = rng.integers(0, owner.size, 2)
        if owner[i] == owner[j]:
            continue
        db, da = pb[j] - pb[i], pa[j] - pa[i]
        if np.hypot(*db) < 2 * radius:
            continue
        ang = np.arctan2(da[1], da[0]) - np.arctan2(db[1], db[0])
        R = geo.rotation(ang)
        t = pa[i] - R @ pb[i]
        hit = np.hypot(*(pb @ R.T + t - pa).T) <= radius
        votes = np.unique(owner[hit]).size
        if votes > best_votes:
            best_votes, best = votes, (R, t)
    if best_votes < MIN_LOOP_PAIRINGS:
        return levels
    R, t = best
    agree: list[tuple[Entity, list[Any], Array]] = []
    rest: list[tuple[Entity, list[Any], Array]] = []
    for lv in loose:
        eb, cs, p = lv
        moved = R @ p + t
        cs.sort(key=lambda c: float(np.hypot(*(c[3] - moved))))
        (agree if np.hypot(*(cs[0][3] - moved)) <= radius else rest).append(lv)
    return sure + agree + rest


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
                    budget_hit = True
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


def fuse(s: State, pairs: Sequence[tuple[int, int]]) -> None:
    """Impose ``x_a = x_b`` for each pair ``(a, b)`` (one joint EKF update with zero
    noise), then marginalize the ``b`` copies out; ``a`` keeps its id, and its label when
    it has one."""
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
    s.remove(*(b for _, b in pairs))


def join(a: State, b: State, probability: float = 0.99,
         node_budget: int = NODE_BUDGET) -> tuple[State, JoinStats]:
    """Join map ``b`` (base: ``a``'s robot pose) into map ``a``: stack both with their
    cross-covariances, find the shared features by JCBB between the maps, fuse them.

    Features of ``a`` that an earlier join left unresolved (uncertain candidates, too few
    to close a loop; ``Entity.info[PENDING]``) are then searched against the rest of
    ``a``; whatever stays unresolved is marked for the next join.
    """
    t0, c0 = time.perf_counter(), time.process_time()
    s, ids_a, ids_b = stack(a, b)
    pending = [i for i in ids_a if s.entity(i).info.pop(PENDING, False)]
    stats = JoinStats(0, 0, False, 0.0)
    unresolved = _resolve(s, ids_a, ids_b, probability, node_budget, stats)
    pending = [i for i in pending if i in s]
    if pending:
        rest = [i for i in ids_a if i in s and i not in set(pending)]
        unresolved += _resolve(s, rest, pending, probability, node_budget, stats)
    for i in unresolved:
        if i in s:
            s.entity(i).info[PENDING] = True
    stats.ms = (time.perf_counter() - t0) * 1e3
    stats.cpu_ms = (time.process_time() - c0) * 1e3
    return s, stats


def _resolve(s: State, ids_a: list[int], ids_b: list[int], probability: float,
             node_budget: int, stats: JoinStats) -> list[int]:
    """Find and fuse the features ``ids_b`` share with ``ids_a``, searching again after
    each fusion (which re-linearizes the rest) until nothing more pairs; returns the
    ``ids_b`` left unresolved."""
    unresolved: list[int] = []
    for _ in range(PASSES):
        hyp = shared_features(s, ids_a, ids_b, probability, node_budget)
        stats.nodes += hyp.nodes
        stats.budget_hit |= hyp.budget_hit
        unresolved = hyp.unresolved
        if not hyp.pairs:
            break
        fuse(s, hyp.pairs)
        stats.shared += len(hyp.pairs)
        done_a = {a_ for a_, _ in hyp.pairs}
        done_b = {b_ for _, b_ in hyp.pairs}
        ids_a = [i for i in ids_a if i not in done_a]
        ids_b = [i for i in ids_b if i not in done_b]
    return unresolved
