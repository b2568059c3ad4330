"""CARMEN reader: message layouts, odometry re-basing, gzip, malformed lines, real logs."""

from __future__ import annotations

import gzip
import itertools
import shutil
from pathlib import Path

import numpy as np
import pytest

from cmlkernel import geometry as geo
from cmlkernel.errors import DataFormatError
from cmlkernel.types import GroundTruth, Odometry
from sensors.laser import Scan
from sensors.logs.carmen import CarmenConfig, CarmenReader, flaser_angles
from sensors.logs.common import Reason, SonarReturns

FIX = Path(__file__).parent / "fixtures" / "logs" / "carmen"


def test_flaser_angle_conventions():
    a = np.rad2deg(flaser_angles(180))
    assert (
        a[0] == pytest.approx(-90)
        and a[-1] == pytest.approx(89)
        and a[1] - a[0] == pytest.approx(1)
    )
    a = np.rad2deg(flaser_angles(181))
    assert a[0] == pytest.approx(-90) and a[-1] == pytest.approx(90)
    a = np.rad2deg(flaser_angles(361))
    assert a[1] - a[0] == pytest.approx(0.5) and a[-1] == pytest.approx(90)
    a = np.rad2deg(flaser_angles(101, fov=np.deg2rad(100)))
    assert a[0] == pytest.approx(-50) and a[-1] == pytest.approx(50)


def _events(path, **kw):
    r = CarmenReader(path, **kw)
    return r, list(r.events())


@pytest.mark.parametrize("compress", [False, True])
def test_fixture_messages(tmp_path, compress):
    path = FIX / "small.log"
    if compress:
        path = tmp_path / "small.log.gz"
        with open(FIX / "small.log", "rb") as src, gzip.open(path, "wb") as dst:
            shutil.copyfileobj(src, dst)
    r, ev = _events(path)
    kinds = [type(e).__name__ for e in ev]
    assert kinds == [
        "Odometry",
        "GroundTruth",
        "Scan",
        "Odometry",
        "GroundTruth",
        "Scan",
        "GroundTruth",
        "Scan",
        "SonarReturns",
    ]
    assert [e.time for e in ev] == sorted(e.time for e in ev)
    assert r.params["robot_frontlaser_offset"] == "0.1"
    # first increment straight ahead
    np.testing.assert_allclose(ev[0].delta, [0.5, 0.0, 0.0])
    # FLASER: 4 beams over 180 degrees, the 8 m beam is at the logged maximum
    f = ev[2]
    assert isinstance(f, Scan) and f.sensor_id == "front"
    np.testing.assert_allclose(np.rad2deg(f.angles), [-90, -45, 0, 45])
    assert f.valid.tolist() == [True, True, False, True]
    np.testing.assert_allclose(f.sensor, [0.1, 0.0, 0.0])
    np.testing.assert_allclose(ev[1].pose, [0.45, 0.02, 0.01])
    # the time-0 ODOM re-bases the odometry: the next increment is from the corrected pose
    ref = np.array([0.45, 0.02, 0.01])
    np.testing.assert_allclose(ev[3].delta, geo.relative(ref, np.array([0.45, 1.02, 1.5807963])))
    assert ev[3].time == 2.0  # 1.9 is placed into its scan interval by the health pass
    assert r.stats[Reason.ODOMETRY_RESET] == 1 and r.stats[Reason.TIME_BACKWARDS] == 0
    assert r.health is not None and r.health.clocks["odometry"].repaired == 1
    # RLASER looks backwards
    rl = ev[5]
    assert rl.sensor_id == "rear"
    np.testing.assert_allclose(rl.sensor, [0.0, 0.0, np.pi])
    np.testing.assert_allclose(np.rad2deg(rl.angles), [-90, 0, 90])
    # ROBOTLASER1: own angles; sensor pose from the laser and robot poses
    rb = ev[7]
    np.testing.assert_allclose(rb.angles, [-1.0, 0.0, 1.0])
    np.testing.assert_allclose(rb.sensor, geo.relative([1.0, 1.0, 1.57], [1.2, 1.0, 1.57]))
    assert rb.valid.tolist() == [True, True, False]
    np.testing.assert_allclose(ev[6].pose, [1.0, 1.0, 1.57])
    # SONAR with offsets; 11 m is beyond the no-echo limit
    s = ev[8]
    assert isinstance(s, SonarReturns) and s.beam_width == 0.5
    assert s.valid.tolist() == [True, False]
    np.testing.assert_allclose(s.sensors, [[0.1, 0, 0], [0, 0.1, 1.5707963]])
    assert r.stats["ignored_message:NEFF"] == 1 and r.stats["ignored_message:TRUEPOS"] == 1


def test_config_turns_off_truth_and_reset():
    r, ev = _events(
        FIX / "small.log", config=CarmenConfig(laser_pose_is_truth=False, reset_on_zero_time=False)
    )
    assert not any(isinstance(e, GroundTruth) for e in ev)
    odo = [e for e in ev if isinstance(e, Odometry)]
    assert len(odo) == 3  # the time-0 line is now an ordinary increment


def test_malformed_lines_raise_with_file_and_line():
    with pytest.raises(DataFormatError) as ei:
        list(CarmenReader(FIX / "bad.log").events())
    assert ei.value.line == 3 and "bad.log" in ei.value.path and "'zero'" in str(ei.value)


def test_skip_bad_lines_counts_them():
    r, ev = _events(FIX / "bad.log", skip_bad_lines=True)
    assert r.stats[Reason.BAD_LINE] == 2
    assert "bad.log:4" in r.stats.examples[1] and "4 beams" in r.stats.examples[1]
    scans = [e for e in ev if isinstance(e, Scan)]
    odo = [e for e in ev if isinstance(e, Odometry)]
    assert len(scans) == 1 and len(odo) == 1
    np.testing.assert_allclose(odo[0].delta, [1.0, 0, 0])


# ----------------------------------------------------------------------------- real data


@pytest.fixture
def intel(real_data):
    p = real_data / "carmen" / "intel-corrected.log.gz"
    if not p.exists():
        pytest.skip(f"Intel CARMEN log not found at {p}")
    return p


def test_real_intel_first_lines(intel):
    r = CarmenReader(intel)
    ev = list(itertools.islice(r.events(), 400))
    scans = [e for e in ev if isinstance(e, Scan)]
    truth = [e for e in ev if isinstance(e, GroundTruth)]
    assert len(scans) == len(truth) > 5
    s = scans[0]
    assert len(s) == 180 and s.time == pytest.approx(32.9068)
    assert s.ranges[0] == pytest.approx(1.09)
    np.testing.assert_allclose(truth[0].pose, [0.600266, -0.0320327, -0.354665])
    assert r.stats[Reason.ODOMETRY_RESET] >= len(scans) - 1


def test_real_intel_scans_overlap_at_the_corrected_poses(intel):
    """Successive scans placed at the log's corrected poses coincide (a few cm); placed
    with the angles mirrored they do not -- the beam convention is right."""
    from scipy.spatial import cKDTree

    r = CarmenReader(intel)
    pairs = []
    pose = None
    prev = None
    for e in itertools.islice(r.events(), 6000):
        if isinstance(e, GroundTruth):
            pose = e.pose
        elif isinstance(e, Scan):
            if prev is not None:
                pairs.append((prev, (e, pose)))
            prev = (e, pose)

    def med(mirror):
        out = []
        for (a, pa), (b, pb) in pairs[::3]:
            sa = Scan(a.time, -a.angles if mirror else a.angles, a.ranges, a.valid)
            sb = Scan(b.time, -b.angles if mirror else b.angles, b.ranges, b.valid)
            out.append(np.median(cKDTree(sa.points("world", pa)).query(sb.points("world", pb))[0]))
        return np.median(out)

    good = med(False)
    assert good < 0.06
    assert med(True) > 3 * good


def test_real_odometry_between_scans_matches_corrected_motion(intel):
    """Odometry composed between scans agrees with the corrected relative poses to a few
    cm per scan pair (odometry drifts, but not per step)."""
    r = CarmenReader(intel)
    odo = np.zeros(3)
    o, g = [], []
    for e in itertools.islice(r.events(), 8000):
        if isinstance(e, Odometry):
            odo = geo.compose(odo, e.delta)
        elif isinstance(e, GroundTruth):
            o.append(odo.copy())
            g.append(e.pose)
    o, g = np.array(o), np.array(g)
    err = geo.pose_difference(geo.relative(o[:-1], o[1:]), geo.relative(g[:-1], g[1:]))
    assert np.median(np.hypot(err[:, 0], err[:, 1])) < 0.1
    assert np.median(np.abs(err[:, 2])) < np.deg2rad(3)
