"""Log health pass: clock report and repair rules, on synthetic stamps and on defects made
from a shipped CARMEN log (zeroed stamps, a clock jump sticking at 4.29e9, six-digit
stamps, zeroed odometry stamps)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cmlkernel.cli import main
from cmlkernel.types import GroundTruth, Odometry
from sensors.laser import Scan
from sensors.logs import defects as D
from sensors.logs.carmen import CarmenReader
from sensors.logs.common import Reason, resolve_data_dir
from sensors.logs.health import HealthConfig, repair_clock, stamp_resolution

FIX = Path(__file__).parent / "fixtures" / "logs" / "carmen"


def _aces() -> Path:
    try:
        p = resolve_data_dir() / "carmen" / "aces-corrected.log.gz"
    except FileNotFoundError:
        pytest.skip("no data folder")
    if not p.exists():
        pytest.skip("no aces log")
    return p


def test_stamp_resolution():
    assert stamp_resolution("11.2459") == pytest.approx(1e-4)
    assert stamp_resolution("1.13486e+09") == pytest.approx(1e4)
    assert stamp_resolution("1234") == 1.0
    assert stamp_resolution("1248272272.841") == pytest.approx(1e-3)
    assert np.isnan(stamp_resolution("pippo"))


@pytest.mark.parametrize("seed", range(6))
def test_repair_keeps_good_intervals_and_replaces_bad_ones(seed):
    rng = np.random.default_rng(seed)
    n = 400
    dt = rng.uniform(0.5, 1.5, n - 1)
    true = 100.0 + np.concatenate([[0], np.cumsum(dt)])
    s = true.copy()
    a, b = sorted(rng.choice(np.arange(50, 350), 2, replace=False))
    s[a:] -= 80.0  # a step back
    s[b:] = 4294967295.0  # stuck
    z = int(rng.integers(10, 40))
    s[z] = 0.0  # one zero stamp: mended from its neighbours
    t, rep, kept = repair_clock(s, np.full(n, 1e-6), HealthConfig())
    assert np.all(np.diff(t) > 0)
    assert rep.backwards >= 1 and rep.jumps >= 1 and rep.zero == 1
    assert rep.duplicates == n - 1 - b
    assert t[z] == pytest.approx(0.5 * (true[z - 1] + true[z + 1]))
    # every kept interval is the log's own, the rest are the period
    own = kept.copy()
    own[z - 1:z + 1] = False
    np.testing.assert_allclose(np.diff(t)[own], np.diff(s)[own], atol=1e-5)
    assert rep.period_s == pytest.approx(np.median(dt), rel=0.1)
    np.testing.assert_allclose(np.diff(t)[~kept], rep.period_s, atol=1e-5)
    assert not rep.trusted and "intervals replaced" in rep.reason
    # a healthy clock is kept exactly and trusted
    t2, rep2, _ = repair_clock(true, np.full(n, 1e-6), HealthConfig())
    assert np.array_equal(t2, true) and rep2.trusted and rep2.repaired == 0


def test_single_backward_stamp_is_mended_without_shifting_the_clock():
    s = np.arange(100.0) * 2.0
    s[40] = s[39] - 1.0
    t, rep, _ = repair_clock(s, None, HealthConfig())
    assert t[40] == pytest.approx(0.5 * (s[39] + s[41]))
    assert np.array_equal(np.delete(t, 40), np.delete(s, 40)) and rep.trusted


def test_coarse_stamps_rebuild_the_clock_from_message_order():
    s = np.where(np.arange(300) < 200, 1.13486e9, 1.13487e9)
    t, rep, _ = repair_clock(s, np.full(300, 1e4), HealthConfig(nominal_period=0.5))
    assert rep.rebuilt and not rep.trusted
    np.testing.assert_allclose(np.diff(t), 0.5)


def _stream(path):
    r = CarmenReader(path)
    ev = list(r.events())
    return r, ev


@pytest.fixture(scope="module")
def aces():
    """The shipped ACES log: path, lines, reader and events (read once)."""
    src = _aces()
    r, ev = _stream(src)
    return src, D.read_lines(src), r, ev


def _content(ev):
    """What a run uses besides the times: increments, reference poses, ranges."""
    odo = np.array([e.delta for e in ev if isinstance(e, Odometry)])
    gt = np.array([e.pose for e in ev if isinstance(e, GroundTruth)])
    sc = [e.ranges for e in ev if isinstance(e, Scan)]
    return odo, gt, sc


def test_zeroed_odometry_times_do_not_re_base_every_line(tmp_path, aces):
    _, lines, r0, ev0 = aces
    r1, ev1 = _stream(D.write_defect(D.zero_odometry_times(lines), tmp_path / "z.log"))
    n_scan = sum(isinstance(e, Scan) for e in ev0)
    assert r1.stats["odometry_reset"] == r0.stats["odometry_reset"] == n_scan
    o0, g0, _ = _content(ev0)
    o1, g1, _ = _content(ev1)
    # the same increments: the path still moves
    assert o1.shape == o0.shape
    np.testing.assert_allclose(o1, o0, atol=1e-12)
    t = np.array([e.time for e in ev1])
    assert np.all(np.diff(t) >= 0)
    odo = r1.health.clocks["odometry"]
    assert odo.zero == odo.n and r1.health.trusted  # the laser clock is intact


@pytest.mark.parametrize("defect", ["zero", "jump", "coarse"])
def test_broken_clocks_are_repaired_and_reported(tmp_path, defect, aces):
    _, lines, _, ev0 = aces
    mutated = {"zero": D.zero_times, "jump": D.clock_jump, "coarse": D.coarse_times}[defect]
    r, ev = _stream(D.write_defect(mutated(lines), tmp_path / f"{defect}.log"))
    t = np.array([e.time for e in ev])
    assert np.all(np.diff(t) >= 0)
    scans = np.array([e.time for e in ev if isinstance(e, Scan)])
    assert np.all(np.diff(scans) > 0)  # no two scans at one instant
    o0, g0, s0 = _content(ev0)
    o1, g1, s1 = _content(ev)
    np.testing.assert_allclose(g1, g0)
    np.testing.assert_allclose(o1, o0, atol=1e-12)
    h = r.health
    assert not h.trusted and h.reason
    laser = h.clocks["laser"]
    kinds = h.kinds()
    assert len(kinds) == len(set(kinds))
    if defect == "zero":
        assert laser.zero == laser.n and "laser:zero" in kinds
    elif defect == "jump":
        assert laser.backwards >= 1 and laser.jumps >= 1 and "laser:jumps" in kinds
        # the part before the jump keeps its own stamps
        t0 = np.array([e.time for e in ev0 if isinstance(e, Scan)])
        head = int(0.25 * len(t0))
        np.testing.assert_allclose(scans[:head], t0[:head])
    else:
        assert laser.rebuilt and laser.resolution_s == pytest.approx(1e4)


def test_run_on_a_zeroed_clock_says_so_and_scores_the_rest(tmp_path, capsys):
    log = D.write_defect(D.zero_times(D.read_lines(FIX / "small.log")), tmp_path / "z.log")
    cfg = tmp_path / "c.yaml"
    cfg.write_text("frontend:\n  kind: clusters\n  max_cluster_size: 10.0\n  min_points: 1\n")
    out = tmp_path / "run"
    code = main(["run", "--dataset", "carmen", str(log), "--config", str(cfg), "--out",
                 str(out), "--no-progress", "--no-plot"])
    assert code == 0
    s = json.loads((out / "summary.json").read_text())
    h = s["log_health"]
    assert h["clock_trusted"] is False and "laser" in h["reason"]
    assert s["log_duration_s"] is None and s["realtime_factor"] is None
    assert "rpe_trans_m" not in s and s["clock_untrusted_reason"]
    assert s["reference_n_truth_poses"] == 2 and s["reference_ate_rmse_m"] is not None
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("warning:")]
    assert err and len(err) == len(set(err)) == len(h["warnings"])
    assert any("laser clock: 3 of 3 stamps are 0" in ln for ln in err)


def test_a_turn_without_odometry_is_matched_from_the_scans(tmp_path, aces):
    """The ACES log without odometry over the scan intervals of its largest turn of at
    least 3 s (over 120 degrees): the scan odometry's global search recovers the motion
    over the gap to within 3 degrees and 0.3 m of the corrected poses; without the search
    (ICP seeded at no motion, nothing to fall back to) it does not."""
    import dataclasses

    from cmlkernel import geometry as geo
    from sensors.logs.command import Dataset, load_run_config
    from sensors.logs.scan_odometry import ScanOdometry

    _, lines, _, _ = aces
    i, j, turn = D.largest_turn(lines, 3.0)
    assert turn > np.deg2rad(120)
    gap, _ = D.drop_odometry(lines, 3.0)
    r, ev = _stream(D.write_defect(gap, tmp_path / "gap.log"))
    assert r.health.counts["scan_intervals_without_odometry"] == j - i
    assert "odometry:missing" in r.health.kinds()
    scans = [k for k, e in enumerate(ev) if isinstance(e, Scan)]
    window = ev[scans[i - 1]:scans[j + 1] + 1]  # laser lines i - 1 .. j + 1
    cfg = load_run_config(Dataset.CARMEN).odometry
    for search in (True, False):
        so = ScanOdometry(dataclasses.replace(cfg, global_search=search))
        pose, gts, seen = np.zeros(3), [], 0
        for e in so.events(iter(window)):
            if isinstance(e, Odometry) and 2 <= seen <= j - i + 1:
                pose = geo.compose(pose, e.delta)  # the increment into window scan `seen`
            elif isinstance(e, GroundTruth):
                gts.append(e.pose)
            elif isinstance(e, Scan):
                seen += 1
        err = geo.pose_difference(pose, geo.relative(gts[1], gts[j - i + 1]))
        good = bool(abs(err[2]) < np.deg2rad(3.0) and np.hypot(err[0], err[1]) < 0.3)
        assert good is search, (search, err, so.counts)
        if search:
            assert so.counts["global_search"] >= j - i


# ----------------------------------------------------------------------------- more defect kinds
def _chain(events, cfg=None):
    """The scan odometry chain over a stream: the composed pose at each scan and the
    counts of the increments' sources."""
    from cmlkernel import geometry as geo
    from sensors.logs.command import Dataset, load_run_config
    from sensors.logs.scan_odometry import ScanOdometry

    so = ScanOdometry(cfg or load_run_config(Dataset.CARMEN).odometry)
    pose, at_scan, ref = np.zeros(3), [], []
    for e in so.events(iter(events)):
        if isinstance(e, Odometry):
            pose = geo.compose(pose, e.delta)
        elif isinstance(e, GroundTruth):
            ref.append(e.pose)
        elif isinstance(e, Scan):
            at_scan.append(pose.copy())
    return np.array(at_scan), np.array(ref), so.counts


def test_truncated_log_names_the_cut_line_or_runs_without_it(tmp_path, capsys):
    lines = D.read_lines(FIX / "small.log")
    cut = D.truncate(lines, 0.6)
    assert len(cut) < len(lines) and cut[-1] and cut[-1] not in lines
    log = D.write_defect(cut, tmp_path / "cut.log")
    out = tmp_path / "run"
    code = main(["run", "--dataset", "carmen", str(log), "--out", str(out), "--no-progress",
                 "--no-plot"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert f"cut.log:{len(cut)}" in err[0] and "Traceback" not in err[0]
    assert not (out / "summary.json").exists()  # nothing left looking complete
    r = CarmenReader(log, skip_bad_lines=True)
    ev = list(r.events())
    whole = [ln for ln in cut[:-1] if ln.startswith(("FLASER", "ROBOTLASER1"))]
    assert sum(isinstance(e, Scan) for e in ev) == len(whole)
    assert r.stats[Reason.BAD_LINE] == 1


def test_duplicated_block_is_reported_and_the_chain_does_not_move_on_copies(tmp_path, aces):
    _, lines, _, ev0 = aces
    dup = D.duplicate_lines(lines, 0.3, 60)
    copies = len(dup) - len(lines)
    assert copies == 60
    n_laser = sum(1 for a, b in zip(dup, dup[1:]) if a == b and a.startswith("FLASER"))
    assert n_laser >= 1
    r, ev = _stream(D.write_defect(dup, tmp_path / "dup.log"))
    t = np.array([e.time for e in ev])
    assert np.all(np.diff(t) >= 0)
    assert np.all(np.diff([e.time for e in ev if isinstance(e, Scan)]) > 0)
    laser = r.health.clocks["laser"]
    assert laser.duplicates == n_laser and "laser:duplicates" in r.health.kinds()
    assert r.health.clocks["odometry"].duplicates >= 1 and "odometry:duplicates" in r.health.kinds()
    assert r.health.trusted
    # the chain: the end pose over the whole log equals the sound log's chain within
    # a few centimetres (a copy of a scan matches its original at no motion)
    p0, g0, _ = _chain(ev0)
    p1, g1, _ = _chain(ev)
    assert len(p1) == len(p0) + n_laser
    np.testing.assert_allclose(p1[-1, :2], p0[-1, :2], atol=0.05)
    assert abs(np.angle(np.exp(1j * (p1[-1, 2] - p0[-1, 2])))) < np.deg2rad(1.0)


def test_dropped_scans_leave_a_reported_gap_bridged_by_the_chain(tmp_path, aces):
    from cmlkernel import geometry as geo

    _, lines, _, ev0 = aces
    gone = D.drop_scans(lines, 0.4, 20)
    assert len(lines) - len(gone) == 20
    r, ev = _stream(D.write_defect(gone, tmp_path / "gone.log"))
    n0 = sum(isinstance(e, Scan) for e in ev0)
    assert sum(isinstance(e, Scan) for e in ev) == n0 - 20
    laser = r.health.clocks["laser"]
    assert laser.gaps >= 1 and laser.max_gap_s > 10 * laser.period_s
    assert "laser:gaps" in r.health.kinds() and r.health.trusted
    # across the gap (about 77 s, 19 m and 50 deg on ACES): the chain's increment into the
    # first scan after it is as good as the wheels' (which are all there is to bridge it)
    p, g, counts = _chain(ev)
    wheel, w = np.zeros(3), []
    for e in ev:
        if isinstance(e, Odometry):
            wheel = geo.compose(wheel, e.delta)
        elif isinstance(e, Scan):
            w.append(wheel.copy())
    t = np.array([e.time for e in ev if isinstance(e, Scan)])
    k = int(np.argmax(np.diff(t))) + 1  # first scan after the gap
    ref = geo.relative(g[k - 1], g[k])
    assert np.hypot(ref[0], ref[1]) > 5.0  # the robot moved across the gap
    err = geo.pose_difference(geo.relative(p[k - 1], p[k]), ref)
    err_w = geo.pose_difference(geo.relative(w[k - 1], w[k]), ref)
    assert np.hypot(err[0], err[1]) <= np.hypot(err_w[0], err_w[1]) + 0.05, (err, err_w)
    assert abs(err[2]) <= abs(err_w[2]) + np.deg2rad(1.0), (err, err_w)
    assert counts["source:icp"] > 400  # the rest of the log is matched as before


def test_blind_scans_fall_back_to_the_wheels(tmp_path, aces):
    _, lines, _, ev0 = aces
    blind = D.max_range_scans(lines, 0.5, 5)
    r, ev = _stream(D.write_defect(blind, tmp_path / "blind.log"))
    scans = [e for e in ev if isinstance(e, Scan)]
    assert len(scans) == sum(isinstance(e, Scan) for e in ev0)
    cfg = r.config.max_range
    n_blind = sum(1 for s in scans if not np.any(np.asarray(s.ranges) < cfg))
    assert n_blind == 5
    _, _, c0 = _chain(ev0)
    p, g, c1 = _chain(ev)
    extra = c1["source:wheel"] - c0["source:wheel"]
    assert 5 <= extra <= 7, (c0, c1)  # into each blind scan and into the one after them
    assert np.all(np.isfinite(p))
