"""URG-04LX rover log reader: tick odometry, beam geometry, malformed lines, real log."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from cmlkernel import geometry as geo
from cmlkernel.errors import DataFormatError
from cmlkernel.types import Odometry
from sensors.laser import Scan
from sensors.logs.common import Reason
from sensors.logs.urg import UrgConfig, UrgReader, wheel_increment
from tests.helpers import numeric_jacobian

FIX = Path(__file__).parent / "fixtures" / "logs" / "urg" / "small.dat"


def test_beam_angles_span_240_degrees():
    a = np.rad2deg(UrgConfig().angles())
    assert a.size == 682
    assert a[0] == pytest.approx(-340 * 360 / 1024) and a[-1] == pytest.approx(341 * 360 / 1024)
    assert a[340] == pytest.approx(0.0)


def test_wheel_increment_geometry_and_covariance():
    cfg = UrgConfig(wheel_noise=0.05, wheel_floor=0.001)
    d, cov = wheel_increment(0.2, 0.2, cfg)
    np.testing.assert_allclose(d, [0.2, 0, 0], atol=1e-12)
    # spin in place: right forward, left back -> pure rotation of d / half_axle
    d, _ = wheel_increment(-0.1, 0.1, cfg)
    np.testing.assert_allclose(d, [0, 0, 0.1 / cfg.half_axle], atol=1e-12)
    # covariance = J diag(var) J^T with J the numeric Jacobian w.r.t. the wheel travels
    dl, dr = 0.15, 0.25
    _, cov = wheel_increment(dl, dr, cfg)
    J = numeric_jacobian(lambda w: wheel_increment(w[0], w[1], cfg)[0], np.array([dl, dr]))
    var = cfg.wheel_noise**2 * np.array([dl, dr]) + cfg.wheel_floor**2
    np.testing.assert_allclose(cov, J @ np.diag(var) @ J.T, rtol=1e-6, atol=1e-14)
    assert np.all(np.linalg.eigvalsh(cov) > 0)


def test_fixture_stream():
    r = UrgReader(FIX)
    ev = list(r.events())
    assert [type(e).__name__ for e in ev] == ["Scan", "Odometry", "Scan", "Odometry", "Scan"]
    np.testing.assert_allclose([e.time for e in ev], [1.0, 1.1, 1.1, 1.2, 1.2])
    mpt = 2 * np.pi * 0.077 / 2000
    np.testing.assert_allclose(ev[1].delta, [100 * mpt, 0, 0], atol=1e-12)
    d = ev[3].delta  # left 0, right 100 ticks: a left turn
    assert d[2] == pytest.approx(100 * mpt / 0.33)
    s = ev[0]
    assert isinstance(s, Scan) and len(s) == 682
    np.testing.assert_allclose(s.sensor, [0.145, 0, 0])
    # straight ahead the wall is 2 m away; the error code 7 mm is not a return
    assert s.ranges[340] == pytest.approx(2.0)
    assert not s.valid[100]
    assert s.valid[340]
    # the first beam (-119.5 deg) sees the right-hand wall 1 m away
    assert s.ranges[0] == pytest.approx(1.0 / abs(np.sin(s.angles[0])), abs=1e-3)
    # beams with no return (0) are invalid
    assert not s.valid[s.ranges == 0].any() and (s.ranges == 0).any()


def test_malformed_lines(tmp_path):
    lines = FIX.read_text().splitlines()
    bad = tmp_path / "bad.dat"
    bad.write_text("\n".join([lines[0], lines[1][:500], lines[2]]) + "\n")
    with pytest.raises(DataFormatError) as ei:
        list(UrgReader(bad).events())
    assert ei.value.line == 2 and "bad.dat" in str(ei.value)
    r = UrgReader(bad, skip_bad_lines=True)
    ev = list(r.events())
    assert r.stats[Reason.BAD_LINE] == 1
    odo = [e for e in ev if isinstance(e, Odometry)]
    assert len(odo) == 1  # the increment spans the skipped line: 100 left, 200 right ticks
    mpt = 2 * np.pi * 0.077 / 2000
    np.testing.assert_allclose(odo[0].delta, wheel_increment(100 * mpt, 200 * mpt, UrgConfig())[0])


@pytest.fixture
def exp1(real_data):
    p = real_data / "urg04lx" / "exp1.dat"
    if not p.exists():
        pytest.skip(f"URG rover log not found at {p}")
    return p


def test_real_first_lines(exp1):
    ev = list(itertools.islice(UrgReader(exp1).events(), 21))
    s = ev[0]
    assert s.time == pytest.approx(212.387282)
    assert s.valid.sum() > 150
    scans = [e for e in ev if isinstance(e, Scan)]
    assert len(scans) == 11
    assert all(b.time > a.time for a, b in zip(scans[:-1], scans[1:], strict=True))
    assert np.median(np.diff([e.time for e in scans])) == pytest.approx(0.1, abs=0.01)


def test_real_tick_scale_agrees_with_scan_matching(exp1):
    """Odometry with 2000 ticks per turn moves scans onto each other: matching scans two
    apart by brute-force ICP gives the translation the ticks say, within 15 %."""
    from scipy.spatial import cKDTree

    ev = list(itertools.islice(UrgReader(exp1).events(), 600))
    scans, poses = [], []
    pose = np.zeros(3)
    for e in ev:
        if isinstance(e, Odometry):
            pose = geo.compose(pose, e.delta)
        else:
            scans.append(e)
            poses.append(pose.copy())
    ratios = []
    for k in range(0, len(scans) - 2, 6):
        rel = geo.relative(poses[k], poses[k + 2])
        if np.hypot(rel[0], rel[1]) < 0.05:
            continue
        A, B = scans[k].points("robot"), scans[k + 2].points("robot")
        x = rel.copy()
        tree = cKDTree(A)
        for it in range(25):
            Bw = geo.transform_point(x, B)
            dist, idx = tree.query(Bw)
            m = dist < max(0.05, 0.3 * 0.8**it)
            P, Q = Bw[m], A[idx[m]]
            mp, mq = P.mean(0), Q.mean(0)
            U, _, Vt = np.linalg.svd((P - mp).T @ (Q - mq))
            Rm = Vt.T @ U.T
            dth = np.arctan2(Rm[1, 0], Rm[0, 0])
            x = geo.compose(np.array([*(mq - Rm @ mp), dth]), x)
        ratios.append(np.hypot(x[0], x[1]) / np.hypot(rel[0], rel[1]))
    assert len(ratios) > 10
    assert 0.85 < np.median(ratios) < 1.15
