"""JCBB: hand-built cases where nearest neighbour fails, exhaustive-search agreement,
incremental joint NIS against the direct computation, budgets and fallbacks."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

import features  # noqa: F401  (registers the point feature)
from cmlkernel.association import (
    AssociationConfig,
    FallbackPolicy,
    Jcbb,
    JointCompatibility,
    NearestNeighbour,
    SequentialCompatibilityNN,
    joint_nis,
)
from cmlkernel.ekf import Ekf, Linearization, linearize_pairings
from cmlkernel.errors import ConfigError
from cmlkernel.feature import get_feature_type
from cmlkernel.state import EntityKind, State
from cmlkernel.types import Measurement, MeasurementKind, Pairing

RB = MeasurementKind.RANGE_BEARING
POINT = get_feature_type("point")
# exact-result tests must not depend on the machine's load: a time budget out of reach
UNHURRIED = AssociationConfig(time_budget=60.0)
#: the search alone, without the rules that leave ambiguous or lone relocating pairings out
SEARCH_ONLY = dict(ambiguity_odds=0.0, relocation_ratio=0.0)


def map_state(robot, robot_cov, points, feature_var):
    """A state with independent, precisely known point features (ids 1, 2, ...)."""
    st = State(np.asarray(robot, float), np.asarray(robot_cov, float))
    ids = []
    for k, p in enumerate(points):
        ids.append(st.add(EntityKind.FEATURE, np.asarray(p, float), {},
                          np.eye(2) * feature_var, ftype="point", label=k))
    return st, ids


def observe(pose, point, R, label=None):
    z = POINT.measure(np.asarray(pose, float), np.asarray(point, float), RB).z
    return Measurement(RB, z, R, label=label)


def labels(h, st):
    return [(p.measurement.label, st.entity(p.feature_id).label) for p in h.pairings]


# ---------------------------------------------------------------------------------------
# hand-built cases: nearest neighbour pairs wrongly, JCBB correctly
# ---------------------------------------------------------------------------------------
def test_two_close_features_nn_swaps_jcbb_does_not():
    # Two well-mapped landmarks 0.3 m apart; the robot is really 0.3 m to the right of
    # its estimate (sigma_y 0.25 m), so landmark 0's return appears exactly where
    # landmark 1 is predicted.
    R = np.diag([0.02**2, np.radians(0.5) ** 2])
    pts = [(5.0, 0.0), (5.0, 0.3)]
    st, (f0, f1) = map_state(np.zeros(3), np.diag([1e-4, 0.25**2, np.radians(0.2) ** 2]),
                             pts, 1e-4)
    ekf = Ekf(st)
    true_pose = np.array([0.0, -0.3, 0.0])
    ms = [observe(true_pose, p, R, k) for k, p in enumerate(pts)]

    nn = NearestNeighbour().associate(ekf, ms)
    assert [(p.measurement.label, p.feature_id) for p in nn.pairings] == [(0, f1), (1, f0)]

    h = Jcbb(UNHURRIED).associate(ekf, ms)
    assert [(p.measurement.label, p.feature_id) for p in h.pairings] == [(0, f0), (1, f1)]
    assert h.unpaired == () and h.dof == 4 and not h.budget_hit
    assert h.joint_nis == pytest.approx(joint_nis(ekf, h.pairings)[0], rel=1e-9)
    # the swapped hypothesis is far outside the joint gate
    swapped = [Pairing(ms[0], f1), Pairing(ms[1], f0)]
    assert joint_nis(ekf, swapped)[0] > 50.0


def test_consistent_heading_offset_nn_shifts_jcbb_recovers():
    # Nine landmarks 5 deg apart on an arc of 10 m; the robot heading is 5 deg off
    # (sigma 4 deg), so every return lands on its neighbour's predicted bearing.
    R = np.diag([0.05**2, np.radians(0.5) ** 2])
    bearings = np.radians(np.arange(-20.0, 21.0, 5.0))
    pts = [(10 * np.cos(b), 10 * np.sin(b)) for b in bearings]
    st, ids = map_state(np.zeros(3), np.diag([4e-4, 4e-4, np.radians(4.0) ** 2]), pts, 4e-4)
    ekf = Ekf(st)
    true_pose = np.array([0.0, 0.0, np.radians(-5.0)])
    ms = [observe(true_pose, p, R, k) for k, p in enumerate(pts)]

    nn = NearestNeighbour().associate(ekf, ms)
    assert [(p.measurement.label, p.feature_id) for p in nn.pairings] == [
        (k, ids[k + 1]) for k in range(8)
    ]
    assert nn.unpaired == (8,)
    scnn = SequentialCompatibilityNN().associate(ekf, ms)
    assert [p.feature_id for p in scnn.pairings] == ids[1:]

    h = Jcbb(UNHURRIED).associate(ekf, ms)
    assert [(p.measurement.label, p.feature_id) for p in h.pairings] == list(enumerate(ids))
    assert h.unpaired == () and h.gated == frozenset()
    assert h.joint_nis == pytest.approx(joint_nis(ekf, h.pairings)[0], rel=1e-9)


def test_unpaired_measurement_that_gates_is_reported():
    # Two returns of the same landmark: the search pairs one, the other gates with it and
    # must not become a new feature.
    R = np.diag([0.05**2, np.radians(1.0) ** 2])
    st, (f0,) = map_state(np.zeros(3), np.eye(3) * 1e-4, [(4.0, 1.0)], 1e-4)
    ekf = Ekf(st)
    ms = [observe(np.zeros(3), (4.0, 1.0), R, 0), observe(np.zeros(3), (4.03, 1.0), R, None),
          observe(np.zeros(3), (-4.0, 0.0), R, None)]
    h = Jcbb(AssociationConfig(time_budget=60.0, ambiguity_odds=0.0)).associate(ekf, ms)
    assert [p.measurement for p in h.pairings] == [ms[0]]
    assert h.unpaired == (1, 2)
    assert h.gated == frozenset({1})
    # with the ambiguity rule the two returns compete for the one feature and nothing
    # tells them apart: neither is paired, neither becomes a feature
    h = Jcbb(UNHURRIED).associate(ekf, ms)
    assert h.pairings == () and h.ambiguous == (0,)
    assert h.unpaired == (0, 1, 2) and h.gated == frozenset({0, 1})


def test_new_landmark_beside_an_uncertain_feature_is_not_paired_with_it():
    # A feature mapped at long range (0.25 m sigma) and two returns 0.45 m apart, the
    # landmark's own and that of its cluster mate, seen for the first time; both are
    # individually compatible with the feature. The search pairs the nearer one; the
    # rival (the other return paired) is nearly as likely, so neither is paired and
    # neither becomes a feature. Once the feature is precise the true return is taken
    # and its mate, far from the feature given that pairing, is free to be mapped.
    R = np.diag([0.05**2, np.radians(0.5) ** 2])
    for var, paired in ((0.25**2, False), (0.03**2, True)):
        st, (f0,) = map_state(np.zeros(3), np.eye(3) * 1e-6, [(6.0, 0.0)], var)
        ekf = Ekf(st)
        ms = [observe(np.zeros(3), (6.0, 0.0), R, 0), observe(np.zeros(3), (6.0, 0.45), R, 1)]
        compat = Jcbb(UNHURRIED).compatibility(ekf, ms, None)
        assert compat.gate[:, 0].tolist() == [True, paired is False]
        h = Jcbb(UNHURRIED).associate(ekf, ms)
        if paired:
            assert labels(h, st) == [(0, 0)] and h.unpaired == (1,) and not h.gated
        else:
            assert h.pairings == () and h.ambiguous == (0,) and h.gated == frozenset({0, 1})


def test_new_landmark_next_to_a_mapped_one_becomes_free_given_the_other_pairings():
    # A new landmark 0.35 m beside a mapped one, 8 m away, robot heading sigma 3 deg: its
    # return is individually compatible with the neighbour, and alone it is paired with it
    # (nothing tells them apart). With three other landmarks paired the heading is pinned:
    # the neighbour's own return takes it and, given those pairings, the new return is far
    # from every feature, so it is not held back from becoming a feature.
    R = np.diag([0.03**2, np.radians(0.3) ** 2])
    mapped = [(5.0, 0.0), (5.0, 3.0), (5.0, -3.0), (8.0, 1.0)]
    st, ids = map_state(np.zeros(3), np.diag([1e-4, 1e-4, np.radians(3.0) ** 2]), mapped, 1e-4)
    ekf = Ekf(st)
    new = observe(np.zeros(3), (8.0, 1.35), R, 99)
    jcbb = Jcbb(UNHURRIED)
    compat = jcbb.compatibility(ekf, [new], None)
    assert compat.gate[0].tolist() == [False, False, False, True]
    alone = jcbb.associate(ekf, [new])
    assert [p.feature_id for p in alone.pairings] == [ids[3]]
    ms = [observe(np.zeros(3), p, R, k) for k, p in enumerate(mapped)] + [new]
    h = jcbb.associate(ekf, ms)
    assert [(p.measurement.label, p.feature_id) for p in h.pairings] == list(enumerate(ids))
    assert h.unpaired == (4,) and h.gated == frozenset()


# ---------------------------------------------------------------------------------------
# random small problems
# ---------------------------------------------------------------------------------------
def random_problem(rng, m, f, linearization=Linearization.STANDARD):
    """Features mapped from an uncertain robot (so correlated with it and each other),
    then the robot moves with drift; returns of some features plus clutter, with
    landmarks close enough together to make several pairs individually compatible."""
    centre = rng.uniform(-1.0, 1.0, 2) + np.array([5.0, 0.0])
    pts = centre + rng.normal(0.0, 0.5, (f, 2))
    st = State(np.zeros(3), np.diag([0.02, 0.02, 0.003]))
    R = np.diag([0.05**2, np.radians(1.5) ** 2])
    for k, p in enumerate(pts):
        meas = observe(np.zeros(3), p + rng.normal(0, 0.05, 2), R)
        init = POINT.initialize(st.robot, meas)
        st.add(EntityKind.FEATURE, init.x, {0: init.G_poses[0]}, init.noise_covariance([meas]),
               ftype="point", label=k)
    ekf = Ekf(st, linearization=linearization)
    # some robot drift and growing uncertainty
    st.robot[:] += rng.normal(0, [0.1, 0.1, 0.03])
    st.cov[:3, :3] += np.diag([0.02, 0.02, 0.002])
    if linearization is Linearization.FEJ:
        ekf.mark_prior()
        st.robot[:] += rng.normal(0, [0.05, 0.05, 0.01])  # estimate moves past the prior
        for e in st.features():
            st.x(e.id)[:] += rng.normal(0, 0.05, 2)  # away from the first estimates
    true_pose = st.robot + rng.normal(0, [0.1, 0.1, 0.03])
    seen = rng.permutation(f)[: min(m, f)]
    ms = [observe(true_pose, pts[k], R, int(k)) for k in seen]
    while len(ms) < m:  # clutter near the landmarks
        ms.append(observe(true_pose, centre + rng.normal(0, 1.0, 2), R, None))
    order = rng.permutation(m)
    ms = [Measurement(RB, mm.z + rng.normal(0, [0.05, np.radians(1.5)]), R, label=mm.label)
          for mm in (ms[i] for i in order)]
    return ekf, ms


def exhaustive(ekf, ms, probability):
    """Best hypothesis over the whole interpretation tree by direct computation.

    Admissible: every pairing individually compatible, each feature used once, and (the
    joint test JCBB makes at every node) every prefix of its pairings in measurement order
    jointly compatible. Best: most pairings, then lowest joint NIS.
    """
    from scipy.stats import chi2

    feats = [e.id for e in ekf.state.features()]
    options = []
    for mm in ms:
        opts = [None]
        for fid in feats:
            d2, dof = joint_nis(ekf, [Pairing(mm, fid)])
            if d2 <= chi2.ppf(probability, dof):
                opts.append(fid)
        options.append(opts)
    cache: dict[tuple, float | None] = {}

    def nis_of(prefix):  # None when some prefix fails the joint test
        if prefix in cache:
            return cache[prefix]
        out = None
        if len(prefix) == 0:
            out = 0.0
        elif nis_of(prefix[:-1]) is not None:
            pairings = [Pairing(ms[i], fid) for i, fid in prefix]
            d2, dof = joint_nis(ekf, pairings)
            out = d2 if d2 <= chi2.ppf(probability, dof) else None
        cache[prefix] = out
        return out

    best = ((), 0.0)
    for combo in itertools.product(*options):
        used = [fid for fid in combo if fid is not None]
        if len(set(used)) != len(used):
            continue
        prefix = tuple((i, fid) for i, fid in enumerate(combo) if fid is not None)
        d2 = nis_of(prefix)
        if d2 is None:
            continue
        if len(prefix) > len(best[0]) or (len(prefix) == len(best[0]) and d2 < best[1]):
            best = (prefix, d2)
    return best


@pytest.mark.parametrize("seed", range(40))
def test_jcbb_matches_exhaustive_search(seed):
    rng = np.random.default_rng(seed)
    m, f = int(rng.integers(1, 7)), int(rng.integers(1, 7))
    ekf, ms = random_problem(rng, m, f)
    # the search alone: the ambiguity rule is checked against a direct computation below
    cfg = AssociationConfig(gate_probability=0.95, node_budget=10**6, time_budget=60.0,
                            ambiguity_odds=0.0)
    h = Jcbb(cfg).associate(ekf, ms)
    best, best_nis = exhaustive(ekf, ms, cfg.gate_probability)
    assert not h.budget_hit
    assert len(h.pairings) == len(best)
    assert h.joint_nis == pytest.approx(best_nis, rel=1e-9, abs=1e-12)
    index = {id(mm): i for i, mm in enumerate(ms)}
    assert tuple((index[id(p.measurement)], p.feature_id) for p in h.pairings) == best


def neg2_log_likelihood(ekf, pairings):
    """``nu^T S^-1 nu + ln det S`` of the stacked innovation, through the EKF."""
    lin = ekf.linearize(pairings)
    _, S = ekf.innovation_covariance(lin)
    L = np.linalg.cholesky(S)
    return joint_nis(ekf, pairings)[0] + 2.0 * float(np.sum(np.log(np.diag(L))))


@pytest.mark.parametrize("seed", range(40))
def test_ambiguity_rule_matches_direct_rival_likelihoods(seed):
    # the default JCBB keeps the search's pairings except those whose measurement, paired
    # with another free individually compatible feature (the rest kept), or whose feature,
    # paired with another unpaired individually compatible measurement, gives a jointly
    # compatible rival that is not 9 times less likely, by direct EKF computations
    from scipy.stats import chi2

    rng = np.random.default_rng(seed)
    m, f = int(rng.integers(1, 7)), int(rng.integers(1, 7))
    ekf, ms = random_problem(rng, m, f)
    base = dict(gate_probability=0.95, node_budget=10**6, time_budget=60.0,
                relocation_ratio=0.0)
    full = Jcbb(AssociationConfig(**base, ambiguity_odds=0.0)).associate(ekf, ms)
    h = Jcbb(AssociationConfig(**base)).associate(ekf, ms)
    index = {id(mm): i for i, mm in enumerate(ms)}
    pairs = [(index[id(p.measurement)], p.feature_id) for p in full.pairings]
    best = neg2_log_likelihood(ekf, list(full.pairings))
    feats = [e.id for e in ekf.state.features()]
    expected_dropped = []
    used = {g for _, g in pairs}
    for a, (i, _) in enumerate(pairs):
        for other in feats:
            if other in used or joint_nis(ekf, [Pairing(ms[i], other)])[0] > chi2.ppf(0.95, 2):
                continue
            rival = list(full.pairings)
            rival[a] = Pairing(ms[i], other)
            nis, dof = joint_nis(ekf, rival)
            rival_odds = neg2_log_likelihood(ekf, rival) - best
            if nis <= chi2.ppf(0.95, dof) and rival_odds < 2 * np.log(9):
                expected_dropped.append(i)
                break
        else:  # two pairings exchanging their features
            for b, (ib, fb) in enumerate(pairs):
                fa = pairs[a][1]
                if b == a or any(joint_nis(ekf, [Pairing(ms[x], f)])[0] > chi2.ppf(0.95, 2)
                                 for x, f in ((i, fb), (ib, fa))):
                    continue
                rival = list(full.pairings)
                rival[a], rival[b] = Pairing(ms[i], fb), Pairing(ms[ib], fa)
                nis, dof = joint_nis(ekf, rival)
                rival_odds = neg2_log_likelihood(ekf, rival) - best
                if nis <= chi2.ppf(0.95, dof) and rival_odds < 2 * np.log(9):
                    expected_dropped.append(i)
                    break
        if i in expected_dropped:
            continue
        # a measurement the hypothesis leaves unpaired, paired with the same feature
        for other_m in range(len(ms)):
                if other_m in {k for k, _ in pairs}:
                    continue
                d2, dof = joint_nis(ekf, [Pairing(ms[other_m], pairs[a][1])])
                if d2 > chi2.ppf(0.95, dof):
                    continue
                rival = list(full.pairings)
                rival[a] = Pairing(ms[other_m], pairs[a][1])
                nis, dof = joint_nis(ekf, rival)
                rival_odds = neg2_log_likelihood(ekf, rival) - best
                if nis <= chi2.ppf(0.95, dof) and rival_odds < 2 * np.log(9):
                    expected_dropped.append(i)
                    break
    kept = [p for p in pairs if p[0] not in expected_dropped]
    assert [(index[id(p.measurement)], p.feature_id) for p in h.pairings] == kept
    assert h.ambiguous == tuple(expected_dropped)
    assert set(h.ambiguous) <= h.gated and set(h.ambiguous) <= set(h.unpaired)
    if kept:
        assert h.joint_nis == pytest.approx(joint_nis(ekf, list(h.pairings))[0], rel=1e-9)


def test_ambiguity_rule_drops_pairings_in_some_random_problems():
    # guard for the comparison above: the rule acts on some problems, not on all
    acted = kept_all = 0
    for seed in range(40):
        rng = np.random.default_rng(seed)
        m, f = int(rng.integers(1, 7)), int(rng.integers(1, 7))
        ekf, ms = random_problem(rng, m, f)
        h = Jcbb(AssociationConfig(gate_probability=0.95, time_budget=60.0)).associate(ekf, ms)
        acted += bool(h.ambiguous)
        kept_all += bool(h.pairings) and not h.ambiguous
    assert acted >= 3 and kept_all >= 10


def test_lone_return_between_two_mates_is_left_unpaired():
    # Two mapped mates 0.45 m apart, 5 m ahead; the heading is 5.5 deg off (sigma 2 deg,
    # the tail of a loop closure): landmark 0's return lands between the two predictions,
    # a little nearer landmark 1's. Alone, nothing tells the two apart: the search prefers
    # the mate, the ambiguity rule leaves the return unpaired and held back from becoming a
    # feature. A second return (a well-separated landmark) pins the heading: both paired.
    R = np.diag([0.03**2, np.radians(0.3) ** 2])
    pts = [(5.0, 0.0), (5.0, 0.45), (4.0, -3.0)]
    cov = np.diag([1e-3, 1e-3, np.radians(2.0) ** 2])
    st, ids = map_state(np.zeros(3), cov, pts, 1e-3)
    ekf = Ekf(st)
    true_pose = np.array([0.0, 0.0, np.radians(-3.0)])
    lone = observe(true_pose, pts[0], R, 0)
    greedy = Jcbb(AssociationConfig(time_budget=60.0, ambiguity_odds=0.0)).associate(ekf, [lone])
    compat = Jcbb(UNHURRIED).compatibility(ekf, [lone], None)
    assert compat.gate[0, :2].all()  # individually compatible with both mates
    assert [p.feature_id for p in greedy.pairings] == [ids[1]]  # the wrong mate
    h = Jcbb(UNHURRIED).associate(ekf, [lone])
    assert h.pairings == () and h.ambiguous == (0,) and h.gated == frozenset({0})
    pinned = Jcbb(UNHURRIED).associate(ekf, [lone, observe(true_pose, pts[2], R, 2)])
    assert labels(pinned, st) == [(0, 0), (2, 2)] and pinned.ambiguous == ()


def test_random_problems_are_ambiguous():
    # guard for the exhaustive comparison: the problems must exercise the search
    multi = 0
    for seed in range(40):
        rng = np.random.default_rng(seed)
        m, f = int(rng.integers(1, 7)), int(rng.integers(1, 7))
        ekf, ms = random_problem(rng, m, f)
        h = Jcbb(AssociationConfig(gate_probability=0.95, time_budget=60.0)).associate(ekf, ms)
        compat = Jcbb(AssociationConfig(gate_probability=0.95)).compatibility(ekf, ms, None)
        multi += int((compat.gate.sum(axis=1) >= 2).any())
        assert h.nodes >= 1
    assert multi >= 15


@pytest.mark.parametrize("linearization", [Linearization.STANDARD, Linearization.FEJ])
@pytest.mark.parametrize("seed", range(6))
def test_incremental_joint_nis_equals_direct(seed, linearization):
    rng = np.random.default_rng(100 + seed)
    ekf, ms = random_problem(rng, 6, 6, linearization)
    jcbb = Jcbb(AssociationConfig(gate_probability=0.999999, new_feature_probability=0.999999))
    compat = jcbb.compatibility(ekf, ms, None)
    # every measurement against every feature, so long hypotheses can be built
    pairs = [(i, j) for i in range(len(ms)) for j in range(len(compat.features))]
    compat.gate[:] = True
    jc = JointCompatibility(ekf, compat, pairs, jcbb.chi2)
    checked = 0
    for _ in range(4):
        jc.reset()
        fcols = rng.permutation(len(compat.features))
        for i, j in zip(rng.permutation(len(ms)), fcols, strict=True):
            assert jc.push(jc.index[(int(i), int(j))], test=False)
            order = [jc.pairs[q] for q in jc.hypothesis]  # in push order
            pairings = [Pairing(ms[a], compat.features[b].id) for a, b in order]
            direct, dof = joint_nis(ekf, pairings)
            assert jc.M == dof
            assert abs(jc.nis - direct) <= 1e-9 * max(1.0, direct)
            # the factor is the Cholesky factor of the EKF's joint innovation covariance,
            # linearized at the current estimate (FEJ gates at the estimate too)
            _, S = ekf.innovation_covariance(linearize_pairings(ekf.state, pairings))
            np.testing.assert_allclose(jc.L @ jc.L.T, S, rtol=1e-10, atol=1e-12)
            checked += 1
        # popping restores the parent's NIS exactly
        nis_before = [None]
        while jc.depth > 1:
            jc.pop()
            order = [jc.pairs[q] for q in jc.hypothesis]
            direct, _ = joint_nis(ekf, [Pairing(ms[a], compat.features[b].id) for a, b in order])
            assert abs(jc.nis - direct) <= 1e-9 * max(1.0, direct)
        del nis_before
    assert checked == 24


def test_joint_test_rejects_what_individual_gates_accept():
    # each return alone is compatible with its landmark (robot sigma_y 0.25 m, offsets of
    # 0.4 m); together they are not: the two landmarks are 3 m apart and well mapped, so
    # offsets in opposite directions cannot come from one robot error (the joint test a
    # well-known implementation skips)
    R = np.diag([0.02**2, np.radians(0.5) ** 2])
    pts = [(5.0, 0.0), (5.0, 3.0)]
    st, (f0, f1) = map_state(np.zeros(3), np.diag([1e-4, 0.25**2, 1e-6]), pts, 1e-4)
    ekf = Ekf(st)
    ms = [observe(np.array([0, -0.4, 0]), pts[0], R), observe(np.array([0, 0.4, 0]), pts[1], R)]
    jcbb = Jcbb(UNHURRIED)
    compat = jcbb.compatibility(ekf, ms, None)
    assert compat.gate.tolist() == [[True, False], [False, True]]
    jc = jcbb.joint(ekf, compat)
    assert jc.push(jc.index[(0, 0)])
    assert not jc.push(jc.index[(1, 1)])
    assert joint_nis(ekf, [Pairing(ms[0], f0), Pairing(ms[1], f1)])[0] > jc.threshold(4)
    h = jcbb.associate(ekf, ms)
    assert len(h.pairings) == 1
    nn = NearestNeighbour().associate(ekf, ms)
    assert [p.feature_id for p in nn.pairings] == [f0, f1]


# ---------------------------------------------------------------------------------------
# budgets and fallbacks
# ---------------------------------------------------------------------------------------
def hard_problem():
    """Twelve returns of a row of close landmarks with a large heading uncertainty: many
    measurements gate with several landmarks and the tree is large."""
    rng = np.random.default_rng(7)
    R = np.diag([0.2**2, np.radians(2.0) ** 2])
    pts = [(6.0 + 0.25 * k, 0.35 * (k % 3)) for k in range(14)]
    st, _ = map_state(np.zeros(3), np.diag([0.05, 0.05, np.radians(5) ** 2]), pts, 0.01)
    ekf = Ekf(st)
    true_pose = np.array([0.1, -0.1, np.radians(3)])
    ms = [Measurement(RB, observe(true_pose, pts[k], R).z + rng.normal(0, [0.2, 0.03]), R,
                      label=k) for k in range(12)]
    return ekf, ms


def test_node_budget_falls_back_to_best_so_far():
    ekf, ms = hard_problem()
    full = Jcbb(AssociationConfig(node_budget=10**6, time_budget=60.0,
                                  **SEARCH_ONLY)).associate(ekf, ms)
    assert not full.budget_hit and full.fallback is None
    assert full.nodes > 200
    scnn = SequentialCompatibilityNN().associate(ekf, ms)
    cut = Jcbb(AssociationConfig(node_budget=40, **SEARCH_ONLY)).associate(ekf, ms)
    assert cut.budget_hit and cut.fallback == FallbackPolicy.BEST.value
    assert cut.nodes <= 40 + 1 + len(ms) * 14  # the first dive is always completed
    assert len(scnn.pairings) <= len(cut.pairings) <= len(full.pairings)
    assert cut.joint_nis == pytest.approx(joint_nis(ekf, cut.pairings)[0], rel=1e-9)


def test_budget_with_scnn_fallback_returns_the_scnn_hypothesis():
    ekf, ms = hard_problem()
    scnn = SequentialCompatibilityNN().associate(ekf, ms)
    cut = Jcbb(AssociationConfig(node_budget=40, fallback="scnn", **SEARCH_ONLY)).associate(ekf, ms)
    assert cut.budget_hit and cut.fallback == "scnn"
    assert [(p.measurement, p.feature_id) for p in cut.pairings] == [
        (p.measurement, p.feature_id) for p in scnn.pairings
    ]
    assert cut.joint_nis == pytest.approx(scnn.joint_nis, rel=1e-12)


def test_time_budget_is_reported():
    ekf, ms = hard_problem()
    cut = Jcbb(AssociationConfig(node_budget=10**9, time_budget=1e-9)).associate(ekf, ms)
    assert cut.budget_hit and cut.fallback == "best"
    assert len(cut.pairings) >= 1


def test_lone_relocating_pairing_is_refused_two_are_kept():
    # The robot's position is uncertain by 0.5 m (a loop closure): the predicted returns
    # of precise landmarks are ten times less certain than the sensor. One return alone
    # is not trusted to move the robot (it could be clutter or a neighbour inside the wide
    # gate); two returns of different landmarks that agree on the pose are kept, and so is
    # a lone return once the robot is well localized.
    R = np.diag([0.03**2, np.radians(0.3) ** 2])
    pts = [(5.0, 1.0), (6.0, -2.0)]
    for sigma, n_seen, kept in ((0.5, 1, False), (0.5, 2, True), (0.02, 1, True)):
        st, ids = map_state(np.zeros(3), np.diag([sigma**2, sigma**2, 1e-6]), pts, 1e-6)
        ekf = Ekf(st)
        ms = [observe(np.array([0.2, 0.1, 0.0]) if sigma > 0.1 else np.zeros(3), p, R, k)
              for k, p in enumerate(pts[:n_seen])]
        h = Jcbb(UNHURRIED).associate(ekf, ms)
        off = Jcbb(AssociationConfig(time_budget=60.0, relocation_ratio=0.0)).associate(ekf, ms)
        assert len(off.pairings) == n_seen  # every return is compatible with its landmark
        if kept:
            assert labels(h, st) == [(k, k) for k in range(n_seen)]
            assert h.relocation_refused == ()
        else:
            assert h.pairings == () and h.relocation_refused == (0,)
            assert h.gated == frozenset({0})


def test_relocation_options_are_validated():
    with pytest.raises(ConfigError, match="relocation_ratio"):
        AssociationConfig(relocation_ratio=0.5)
    with pytest.raises(ConfigError, match="min_relocation_pairings"):
        AssociationConfig(min_relocation_pairings=0)


def test_fej_gates_at_the_current_estimate():
    # A feature whose estimate moved 1.5 m from its first estimate (a loop closure): the
    # gate's S is that of the innovation at the estimate, as with standard linearization,
    # so the feature's own return stays inside it.
    R = np.diag([0.03**2, np.radians(0.5) ** 2])
    d2 = {}
    for lin in (Linearization.STANDARD, Linearization.FEJ):
        st, (f0,) = map_state(np.zeros(3), np.diag([1e-4, 1e-4, 1e-6]), [(3.0, 0.0)], 1e-4)
        st.mean[st.entity(f0).slice] = [3.0, 1.5]  # moved; first estimate stays (3, 0)
        ekf = Ekf(st, lin)
        m = observe(np.zeros(3), (3.0, 1.52), R, 0)
        compat = Jcbb(UNHURRIED).compatibility(ekf, [m], None)
        d2[lin] = compat.d2[0, 0]
        assert compat.gate[0, 0]
        assert joint_nis(ekf, [Pairing(m, f0)])[0] == pytest.approx(d2[lin], rel=1e-9)
    assert d2[Linearization.FEJ] == pytest.approx(d2[Linearization.STANDARD], rel=1e-12)
