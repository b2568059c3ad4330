"""UTIAS MRCLAM reader: barcodes, dropped readings, truth interpolation, and the real data."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from cmlkernel import geometry as geo
from cmlkernel.errors import DataFormatError
from cmlkernel.types import Detections, GroundTruth, Velocity
from sensors.logs.common import DataNotFoundError, Reason
from sensors.logs.utias import TruthInterpolator, UtiasConfig, UtiasReader, VelocityNoise

FIX = Path(__file__).parent / "fixtures" / "logs" / "utias"


def test_fixture_stream():
    r = UtiasReader(1, FIX)
    assert r.barcodes == {5: 1, 14: 2, 63: 6, 81: 7}
    assert set(r.landmarks) == {6, 7} and r.robot_subjects == {1, 2}
    ev = list(r.events())
    assert [e.time for e in ev] == sorted(e.time for e in ev)
    vel = [e for e in ev if isinstance(e, Velocity)]
    truth = [e for e in ev if isinstance(e, GroundTruth)]
    dets = [e for e in ev if isinstance(e, Detections)]
    # detections: 63 at 100.25 (robot 2 dropped), 81 at 100.75 (unknown 99 dropped);
    # 101.5 saw only robot 2 and yields nothing
    assert [(d.time, [m.label for m in d.measurements]) for d in dets] == [
        (100.25, [6]),
        (100.75, [7]),
    ]
    assert dets[0].measurements[0].attrs == {"barcode": 63}
    assert r.stats[Reason.OTHER_ROBOT] == 2 and r.stats[Reason.UNKNOWN_BARCODE] == 1
    # truth at the first odometry time, both measurement times; none after 100.8 (101, 102)
    assert [t.time for t in truth] == [100.0, 100.25, 100.75]
    assert r.stats[Reason.NO_TRUTH] == 2
    # interpolation across the +-pi seam: halfway between 3.1 and -3.1 is pi
    assert abs(geo.wrap_angle(truth[0].pose[2] - np.pi)) < 1e-9
    np.testing.assert_allclose(truth[0].pose[:2], [0.01, 0.0])
    # velocities: cut at 100.25 and 100.75, held 1 s after 101
    assert [(v.time, v.dt) for v in vel] == [
        (100.25, 0.25),
        (100.5, 0.25),
        (100.75, 0.25),
        (101.0, 0.25),
        (102.0, 1.0),
    ]
    assert sum(v.dt for v in vel) == pytest.approx(2.0)
    assert vel[2].omega == 0.2 and vel[2].v == 0.1
    m0 = dets[0].measurements[0]
    cfg = UtiasConfig()
    np.testing.assert_allclose(
        m0.R, np.diag([(cfg.sigma_range + cfg.range_fraction * 1.975) ** 2, cfg.sigma_bearing**2])
    )
    np.testing.assert_allclose(vel[0].cov, VelocityNoise().covariance(0.1, 0.0, 0.25))
    # the random-walk model: the increment covariance of a split interval adds up to the
    # whole interval's (to first order in dt)
    n = VelocityNoise()
    np.testing.assert_allclose(
        n.covariance(0.1, 0.2, 0.5) * 0.5**2, 2 * n.covariance(0.1, 0.2, 0.25) * 0.25**2
    )


def test_odometry_calibration_is_applied():
    cfg = UtiasConfig(odometry_lag=0.15, v_scale=0.9, omega_scale=0.8, omega_bias=-0.01)
    raw = list(UtiasReader(1, FIX).odometry_records())
    cal = list(UtiasReader(1, FIX, cfg).odometry_records())
    assert len(raw) == len(cal) == 4
    for (t0, v0, w0), (t1, v1, w1) in zip(raw, cal):
        assert t1 == pytest.approx(t0 + 0.15)
        assert v1 == pytest.approx(0.9 * v0)
        assert w1 == pytest.approx(0.8 * w0 - 0.01)


def test_velocity_noise_is_positive_definite_at_rest():
    c = VelocityNoise().covariance(0.0, 0.0)
    assert np.all(np.linalg.eigvalsh(c) > 0)


def test_truth_interpolator_respects_gaps():
    samples = iter([(0.0, np.zeros(3)), (1.0, np.array([1.0, 0, 0])), (5.0, np.array([2.0, 0, 0]))])
    it = TruthInterpolator(samples, max_gap=2.0)
    assert it.at(-1.0) is None
    np.testing.assert_allclose(it.at(0.5), [0.5, 0, 0])
    assert it.at(3.0) is None  # inside a 4 s gap
    np.testing.assert_allclose(it.at(5.0), [2.0, 0, 0])
    assert it.at(6.0) is None


def test_malformed_and_skipped_lines(tmp_path):
    d = tmp_path / "ds"
    shutil.copytree(FIX, d)
    p = d / "Robot1_Measurement.dat"
    lines = p.read_text().splitlines()
    lines.insert(3, "100.300 \t 63 \t abc \t 0.1")
    lines.insert(5, "100.400 \t 6.5 \t 1.0 \t 0.1")
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataFormatError) as ei:
        list(UtiasReader(1, d).events())
    assert ei.value.line == 4 and ei.value.path == str(p)
    r = UtiasReader(1, d, skip_bad_lines=True)
    dets = [e for e in r.events() if isinstance(e, Detections)]
    assert len(dets) == 2 and r.stats[Reason.BAD_LINE] == 2
    assert "barcode" in r.stats.examples[1]


def test_missing_robot_is_reported():
    with pytest.raises(DataNotFoundError, match="Robot3_Odometry"):
        UtiasReader(3, FIX)


# ----------------------------------------------------------------------------- real data


@pytest.fixture
def dataset6(real_data):
    d = real_data / "utias_mrclam" / "MRCLAM_Dataset6"
    if not (d / "Barcodes.dat").exists():
        pytest.skip(f"UTIAS MRCLAM dataset 6 not found in {d}")
    return d


def test_real_robot2_measurements_project_onto_landmarks(dataset6):
    """README: 792 of robot 2's 4,031 measurements are of other robots, and projecting the
    rest from Vicon lands 0.14 m (median) from the landmark truth."""
    r = UtiasReader(2, dataset6, UtiasConfig(truth_period=0.0))
    truth_at: dict[float, np.ndarray] = {}
    errs = []
    n = 0
    for e in r.events():
        if isinstance(e, GroundTruth):
            truth_at[e.time] = e.pose
        elif isinstance(e, Detections):
            pose = truth_at[e.time]
            for m in e.measurements:
                n += 1
                p = geo.transform_point(pose, m.z[0] * np.array([np.cos(m.z[1]), np.sin(m.z[1])]))
                errs.append(np.hypot(*(p - r.landmarks[m.label].xy)))
    assert r.stats[Reason.OTHER_ROBOT] == 792
    assert n + r.stats[Reason.OTHER_ROBOT] + r.stats[Reason.UNKNOWN_BARCODE] == 4031
    assert 0.10 < np.median(errs) < 0.18
    assert np.percentile(errs, 90) < 0.4


def _heading_drift(reader: UtiasReader, window: float) -> float:
    """RMS difference (rad) between the integrated commanded turn and the Vicon heading
    change over ``window``-second windows, one window start per second."""
    odo = np.array(list(reader.odometry_records()))
    truth = list(reader.truth_records())
    tv = np.array([t for t, _ in truth])
    hv = np.unwrap(np.array([p[2] for _, p in truth]))
    dt = 0.01
    t = np.arange(max(odo[0, 0], tv[0]) + 1.0, min(odo[-1, 0], tv[-1]) - 1.0, dt)
    w = odo[np.clip(np.searchsorted(odo[:, 0], t, side="right") - 1, 0, None), 2]
    heading = np.concatenate([[0.0], np.cumsum(w * dt)])[:-1]
    vicon = np.interp(t, tv, hv)
    k = int(round(window / dt))
    a = np.arange(0, t.size - k, int(round(1.0 / dt)))
    e = (heading[a + k] - heading[a]) - (vicon[a + k] - vicon[a])
    return float(np.sqrt(np.mean(e**2)))


def test_real_packaged_calibration_reduces_heading_drift(dataset6):
    """The packaged odometry calibration (lag, scales, turn-rate bias fitted against
    Vicon) integrates closer to Vicon's heading than the raw commands, on two robots."""
    from sensors.logs.command import Dataset, load_run_config

    cal = load_run_config(Dataset.UTIAS).reader
    assert cal.omega_scale < 1 and cal.omega_bias < 0 and cal.odometry_lag > 0
    for robot in (2, 4):
        raw = _heading_drift(UtiasReader(robot, dataset6), 20.0)
        fitted = _heading_drift(UtiasReader(robot, dataset6, cal), 20.0)
        assert fitted < 0.9 * raw, (robot, raw, fitted)


def test_real_robot1_truth_ends_early(dataset6):
    r = UtiasReader(1, dataset6)
    vicon_start = next(r.truth_records())[0]
    last_truth = last = None
    for e in r.events():
        if isinstance(e, GroundTruth):
            last_truth = e.time
        last = e.time
    assert 760 < last_truth - vicon_start < 775  # Vicon covers only the first 772 s
    assert last - vicon_start > 850
    assert r.stats[Reason.NO_TRUTH] > 0


def test_real_first_lines(dataset6):
    r = UtiasReader(4, dataset6)
    ev = r.events()
    first = next(ev)
    assert isinstance(first, GroundTruth) and first.time == pytest.approx(1248444191.043)
    v = next(ev)
    assert isinstance(v, Velocity) and (v.v, v.omega) == (0.086, -0.398)
    assert v.dt == pytest.approx(0.05, abs=1e-6)
    det = next(e for e in ev if isinstance(e, Detections))
    assert det.time == pytest.approx(1248444200.196)
    subjects = {m.label for m in det.measurements}
    assert subjects == {17}  # barcode 16 -> subject 17; barcode 41 is robot 3 (dropped)
