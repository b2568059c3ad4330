"""Victoria Park reader: car model, event stream, malformed lines, and the real log."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from cmlkernel import geometry as geo
from cmlkernel.errors import DataFormatError
from cmlkernel.types import Detections, MeasurementKind, Odometry
from sensors.logs.common import PositionFix, Reason
from sensors.logs.victoria_park import (
    CarModel,
    CarNoise,
    VehicleOrigin,
    VictoriaParkConfig,
    VictoriaParkReader,
    car_rates,
    compound_segments,
)
from tests.helpers import numeric_jacobian

FIX = Path(__file__).parent / "fixtures" / "logs"


@pytest.mark.parametrize("origin", list(VehicleOrigin))
def test_car_rate_jacobian_matches_finite_differences(origin):
    car = CarModel()
    for v, s in [(3.0, 0.2), (0.5, -0.45), (6.0, 0.0)]:
        _, J = car_rates(np.array([v]), np.array([s]), car, origin)
        num = numeric_jacobian(
            lambda u: car_rates(u[:1], u[1:], car, origin)[0][0], np.array([v, s])
        )
        np.testing.assert_allclose(J[0], num, rtol=1e-6, atol=1e-8)


def test_car_rates_follow_the_documented_model():
    """The robot-frame rate, rotated into the world, is the README's Euler model."""
    car = CarModel()
    v, s, phi, dt = 2.5, 0.3, 0.7, 0.025
    vc = v / (1 - np.tan(s) * car.H / car.L)
    x1 = dt * (
        vc * np.cos(phi) - vc / car.L * np.tan(s) * (car.a * np.sin(phi) + car.b * np.cos(phi))
    )
    y1 = dt * (
        vc * np.sin(phi) + vc / car.L * np.tan(s) * (car.a * np.cos(phi) - car.b * np.sin(phi))
    )
    p1 = phi + dt * vc / car.L * np.tan(s)
    rate, _ = car_rates(np.array([v]), np.array([s]), car)
    world = geo.rotation(phi) @ rate[0, :2] * dt
    np.testing.assert_allclose(world, [x1, y1], rtol=1e-12)
    assert phi + dt * rate[0, 2] == pytest.approx(p1)
    # the rear axle moves straight ahead in its own frame
    ra, _ = car_rates(np.array([v]), np.array([s]), car, VehicleOrigin.REAR_AXLE)
    assert ra[0, 1] == 0.0 and ra[0, 0] == pytest.approx(vc)


def test_fixture_stream_order_cuts_and_values():
    cfg = VictoriaParkConfig(noise=CarNoise(sigma_speed=0.1, speed_fraction=0.0, sigma_steer=0.01))
    r = VictoriaParkReader(FIX / "victoria_park", cfg)
    ev = list(r.events(compound=False))
    times = [e.time for e in ev]
    assert times == sorted(times)
    odo = [e for e in ev if isinstance(e, Odometry)]
    dets = [e for e in ev if isinstance(e, Detections)]
    gps = [e for e in ev if isinstance(e, PositionFix)]
    # 5 input intervals, two of them cut by the scans at 1.06 and 1.11
    assert len(odo) == 7
    assert [d.time for d in dets] == [0.99, 1.06, 1.11]
    assert any(o.time == pytest.approx(1.06) for o in odo)
    assert any(o.time == pytest.approx(1.11) for o in odo)
    # total time integrated = 1.125 - 1.0
    dts = np.diff([1.0] + [o.time for o in odo])
    assert dts.sum() == pytest.approx(0.125)
    # straight at 2 m/s for 0.05 s
    straight = sum(o.delta for o in odo[:2])
    np.testing.assert_allclose(straight, [0.1, 0.0, 0.0], atol=1e-12)
    # a cut interval adds up to the uncut increment and covariance
    rate, J = car_rates(np.array([2.0]), np.array([0.1]), cfg.car)
    cut = [o for o in odo if 1.05 < o.time <= 1.075 + 1e-12]
    assert len(cut) == 2
    np.testing.assert_allclose(sum(o.delta for o in cut), 0.025 * rate[0], rtol=1e-9)
    Q = np.diag([0.1**2, 0.01**2])
    np.testing.assert_allclose(sum(o.cov for o in cut), 0.025**2 * J[0] @ Q @ J[0].T, rtol=1e-9)
    # stopped: no motion
    np.testing.assert_allclose(odo[-1].delta, 0.0)
    # measurements: bearing - pi/2, diameter kept
    m = dets[1].measurements
    assert len(m) == 2 and m[0].kind is MeasurementKind.RANGE_BEARING
    np.testing.assert_allclose(m[0].z, [20.0, 0.7854 - np.pi / 2], atol=1e-12)
    np.testing.assert_allclose(m[1].z, [15.0, 2.35619 - np.pi / 2], atol=1e-12)
    assert m[1].attrs == {"diameter": 0.4}
    np.testing.assert_allclose(m[0].sensor, 0.0)
    np.testing.assert_allclose(m[0].R, np.diag([cfg.sigma_range**2, cfg.sigma_bearing**2]))
    # gps: the last fix jumps 50 m in 0.05 s
    assert [g.jump for g in gps] == [False, False, True]
    assert r.stats[Reason.GPS_JUMP] == 1


def _sequential(us, Qs):
    """Compounding one increment at a time with first-order covariance propagation."""
    d, P = np.zeros(3), np.zeros((3, 3))
    for u, Q in zip(us, Qs, strict=True):
        d, J1, J2 = geo.compose(d, u, jacobians=True)
        P = J1 @ P @ J1.T + J2 @ Q @ J2.T
    return d, P


def test_compound_segments_equals_sequential_compounding():
    rng = np.random.default_rng(3)
    k = 40
    u = np.column_stack([rng.uniform(0, 0.3, k), rng.normal(0, 0.05, k), rng.normal(0, 0.2, k)])
    A = rng.normal(size=(k, 3, 3)) * 1e-2
    Q = A @ np.swapaxes(A, 1, 2)
    ends = np.zeros(k, dtype=bool)
    ends[[0, 6, 7, 25]] = True  # one-row segments too; rows 26.. make an open segment
    D, C, last = compound_segments(u, Q, ends)
    np.testing.assert_array_equal(last, [0, 6, 7, 25, 39])
    first = [0, 1, 7, 8, 26]
    for s, (a, b) in enumerate(zip(first, last, strict=True)):
        d, P = _sequential(u[a : b + 1], Q[a : b + 1])
        np.testing.assert_allclose(D[s], d, atol=1e-12)
        np.testing.assert_allclose(C[s], P, rtol=1e-9, atol=1e-15)
        np.testing.assert_array_equal(C[s], C[s].T)


def test_compounded_motion_ends_at_scans_and_fixes_and_equals_per_input_motion():
    cfg = VictoriaParkConfig(noise=CarNoise(sigma_speed=0.1, speed_fraction=0.0, sigma_steer=0.01))
    r = VictoriaParkReader(FIX / "victoria_park", VictoriaParkConfig(cfg.car, cfg.noise, block=2))
    per_input = list(r.events(compound=False))
    comp = list(r.events())
    odo = [e for e in comp if isinstance(e, Odometry)]
    # one increment per scan or fix after the first input (1.05, 1.06, 1.10, 1.11), and
    # the motion after the last one; the scan at 0.99 and the fix at 1.0 precede any input
    assert [o.time for o in odo] == pytest.approx([1.05, 1.06, 1.1, 1.11, 1.125])
    i = 0
    for o in odo:
        group = []
        while i < len(per_input) and per_input[i].time <= o.time + 1e-12:
            if isinstance(per_input[i], Odometry):
                group.append(per_input[i])
            i += 1
        d, P = _sequential([g.delta for g in group], [g.cov for g in group])
        np.testing.assert_allclose(o.delta, d, atol=1e-12)
        np.testing.assert_allclose(o.cov, P, rtol=1e-9, atol=1e-18)
    assert [type(e) for e in comp if not isinstance(e, Odometry)] == [
        type(e) for e in per_input if not isinstance(e, Odometry)
    ]


def test_steer_offset_and_laser_time_offset():
    base = VictoriaParkReader(FIX / "victoria_park")
    cfg = VictoriaParkConfig(steer_offset=0.02, laser_time_offset=-0.005)
    shifted = VictoriaParkReader(FIX / "victoria_park", cfg)
    # the steering offset is added to the logged angle before the car model
    odo = list(shifted.motion())
    rate, _ = car_rates(np.array([2.0]), np.array([0.1 + 0.02]), cfg.car)
    np.testing.assert_allclose(odo[2].delta, 0.025 * rate[0], rtol=1e-12)
    straight, _ = car_rates(np.array([2.0]), np.array([0.02]), cfg.car)
    np.testing.assert_allclose(odo[0].delta, 0.025 * straight[0], rtol=1e-12)
    # scans move earlier by 5 ms, and the motion ends at the shifted times
    t0 = [d.time for d in base.detections()]
    t1 = [d.time for d in shifted.detections()]
    np.testing.assert_allclose(np.array(t1) - t0, -0.005, atol=1e-12)
    ends = [e.time for e in shifted.events() if isinstance(e, Odometry)]
    assert any(abs(t - 1.055) < 1e-9 for t in ends)


def test_rear_axle_origin_puts_the_laser_offset_in_the_sensor_pose():
    cfg = VictoriaParkConfig(origin=VehicleOrigin.REAR_AXLE, range_to_centre=True)
    dets = list(VictoriaParkReader(FIX / "victoria_park", cfg).detections())
    m = dets[0].measurements[0]
    np.testing.assert_allclose(m.sensor, [3.78, 0.5, 0.0])
    assert m.z[0] == pytest.approx(10.0 + 0.15)


def test_malformed_line_names_file_and_line():
    r = VictoriaParkReader(FIX / "victoria_park_bad")
    with pytest.raises(DataFormatError) as ei:
        list(r.events())
    assert ei.value.line == 2 and ei.value.path.endswith("measurements.dat")


def test_skip_bad_lines_counts_them():
    r = VictoriaParkReader(FIX / "victoria_park_bad", skip_bad_lines=True)
    dets = [e for e in r.events() if isinstance(e, Detections)]
    assert [len(d.measurements) for d in dets] == [1, 1, 1]
    assert r.stats[Reason.BAD_LINE] == 2
    assert "measurements.dat:4" in r.stats.examples[1]


# ----------------------------------------------------------------------------- real data


@pytest.fixture
def vp(real_data):
    d = real_data / "victoria_park"
    if not (d / "inputs.dat").exists():
        pytest.skip(f"Victoria Park data not found in {d}")
    return VictoriaParkReader(real_data)


def _first_seconds(reader, seconds):
    return itertools.takewhile(lambda e: e.time <= seconds, reader.events())


def _rigid_align(a, b):
    ma, mb = a.mean(0), b.mean(0)
    U, _, Vt = np.linalg.svd((a - ma).T @ (b - mb))
    D = np.diag([1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return (a - ma) @ R.T + mb


def test_real_dead_reckoning_follows_gps_over_80_s(vp):
    pose = np.zeros(3)
    dr, gps = [], []
    for e in _first_seconds(vp, 80.0):
        if isinstance(e, Odometry):
            pose = geo.compose(pose, e.delta)
        elif isinstance(e, PositionFix) and not e.jump:
            dr.append(pose[:2].copy())
            gps.append(e.xy)
    dr, gps = np.array(dr), np.array(gps)
    travelled = np.linalg.norm(np.diff(dr, axis=0), axis=1).sum()
    assert travelled > 100.0  # the car really moves in these 80 s
    err = np.linalg.norm(_rigid_align(dr, gps) - gps, axis=1)
    assert np.median(err) < 3.0 and np.max(err) < 6.0


def _successive_scan_agreement(reader, seconds):
    pose = np.zeros(3)
    scans = []
    for e in _first_seconds(reader, seconds):
        if isinstance(e, Odometry):
            pose = geo.compose(pose, e.delta)
        elif isinstance(e, Detections) and e.measurements:
            z = np.array([m.z for m in e.measurements])
            pts = np.stack([z[:, 0] * np.cos(z[:, 1]), z[:, 0] * np.sin(z[:, 1])], -1)
            scans.append(
                geo.transform_point(pose, geo.transform_point(e.measurements[0].sensor, pts))
            )
    d = []
    for a, b in zip(scans[:-1], scans[1:], strict=True):
        nn = np.linalg.norm(a[:, None] - b[None], axis=2).min(1)
        d.extend(nn[nn < 1.0])
    return np.median(d), len(d)


def test_real_successive_scans_agree_with_bearing_minus_half_pi(vp, real_data):
    med, n = _successive_scan_agreement(vp, 60.0)
    assert n > 1000 and med < 0.09
    # the wrong frame convention (bearing used as is) makes them disagree
    wrong = VictoriaParkReader(real_data, VictoriaParkConfig(bearing_offset=0.0))
    med_wrong, _ = _successive_scan_agreement(wrong, 60.0)
    assert med_wrong > 2 * med


def test_real_first_lines_and_counts(vp):
    ev = list(itertools.islice(vp.events(), 400))
    assert isinstance(ev[0], PositionFix) or isinstance(ev[0], Detections)
    first = next(e for e in ev if isinstance(e, Detections))
    assert first.time == pytest.approx(0.852)
    np.testing.assert_allclose(first.measurements[0].z, [20.46202, 0.88575 - np.pi / 2])
    assert first.measurements[0].attrs["diameter"] == pytest.approx(0.35404)
    assert all(a.time <= b.time for a, b in zip(ev[:-1], ev[1:], strict=True))


def _turning_agreement(reader, seconds):
    """Median nearest-neighbour distance of tree detections of successive scans taken while
    the car turns faster than 0.2 rad/s, projected with dead reckoning."""
    pose = np.zeros(3)
    prev = None
    d = []
    heading_prev, t_prev = 0.0, None
    for e in _first_seconds(reader, seconds):
        if isinstance(e, Odometry):
            pose = geo.compose(pose, e.delta)
        elif isinstance(e, Detections) and e.measurements:
            z = np.array([m.z for m in e.measurements])
            pts = np.stack([z[:, 0] * np.cos(z[:, 1]), z[:, 0] * np.sin(z[:, 1])], -1)
            w = geo.transform_point(pose, pts)
            turning = (
                t_prev is not None
                and abs(geo.wrap_angle(pose[2] - heading_prev)) / max(e.time - t_prev, 1e-3) > 0.2
            )
            if prev is not None and turning:
                nn = np.linalg.norm(prev[:, None] - w[None], axis=2).min(1)
                d.extend(nn[nn < 2.0])
            prev, heading_prev, t_prev = w, pose[2], e.time
    return float(np.median(d)), len(d)


def test_real_laser_offset_is_ahead_of_the_front_axle(vp, real_data):
    """The laser sits a = 3.78 m ahead of the rear axle (0.95 m ahead of the front axle):
    with it, trees seen in successive scans during turns agree about twice as well as with
    a = 0.95 m from the rear axle."""
    good, n = _turning_agreement(vp, 150.0)
    wrong = VictoriaParkReader(real_data, VictoriaParkConfig(car=CarModel(a=0.95)))
    bad, _ = _turning_agreement(wrong, 150.0)
    assert n > 300
    assert good < 0.16 and bad > 1.5 * good
