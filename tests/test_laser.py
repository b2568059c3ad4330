"""Scanner models and scans."""

from __future__ import annotations

import numpy as np
import pytest

from cmlkernel import geometry as geo
from cmlkernel.errors import CmlError, ConfigError
from sensors.laser import (
    CustomScannerConfig,
    Frame,
    LadarConfig,
    RangeNoise,
    Scan,
    ScanLengthError,
    SickLmsConfig,
    SickRangeMode,
    Urg04lxConfig,
    custom_scanner,
    ladar,
    ladar_beam_angle,
    scanner_from_mapping,
    sick_lms,
    urg04lx,
)


def test_urg04lx_geometry():
    m = urg04lx()
    assert m.n_beams == 682
    step = 2 * np.pi / 1024
    np.testing.assert_allclose(m.angles[0], (44 - 384) * step)
    np.testing.assert_allclose(m.angles[-1], (725 - 384) * step)
    np.testing.assert_allclose(np.diff(m.angles), step)
    # step 384 looks straight ahead
    assert abs(m.angles[384 - 44]) < 1e-12
    assert np.degrees(m.fov) == pytest.approx(681 * 360 / 1024)
    assert (m.min_range, m.max_range) == (0.02, 5.6)
    # noise: 10 mm below 1 m, 1 % beyond
    np.testing.assert_allclose(m.noise.std([0.5, 1.0, 3.0]), [0.01, 0.01, 0.03])


def test_urg_error_codes_and_limits_are_masked():
    m = urg04lx()
    mm = np.full(682, 1500)
    mm[[0, 10, 20, 30]] = [0, 1, 7, 19]  # error codes
    mm[40] = 20  # DMIN itself is a range
    mm[50] = 5600
    mm[60] = 5601
    scan = m.scan_from_mm(mm, time=2.5)
    assert not scan.valid[[0, 10, 20, 30, 60]].any()
    assert scan.valid[[40, 50]].all()
    assert scan.n_valid == 682 - 5
    assert scan.points().shape == (677, 2)
    assert scan.time == 2.5 and scan.noise == m.noise


def test_urg_cluster_angles():
    m = urg04lx(Urg04lxConfig(cluster=3), start=44, end=52)
    step = 2 * np.pi / 1024
    np.testing.assert_allclose(m.angles, (np.array([45, 48, 51]) - 384) * step)


def test_ladar_matches_paper_formula():
    """Section 2.1 of paper 000: p_j = p_c + l_j u_j - l_d (cos th_c, sin th_c)."""
    l_d = 0.25
    m = ladar(LadarConfig(l_d=l_d))
    assert m.n_beams == 271
    rng = np.random.default_rng(3)
    lj = rng.uniform(0.5, 20.0, 271)
    xc, yc, thc = 1.5, -2.0, 0.7
    scan = m.scan(lj)
    pts = scan.points(Frame.WORLD, (xc, yc, thc))
    j = np.arange(271)
    a = (j - 45) * np.pi / 180 + thc - np.pi / 2
    paper = np.stack([xc + lj * np.cos(a) - l_d * np.cos(thc),
                      yc + lj * np.sin(a) - l_d * np.sin(thc)], -1)
    np.testing.assert_allclose(pts, paper, atol=1e-12)
    np.testing.assert_allclose(m.angles, ladar_beam_angle(j))
    assert abs(m.angles[135]) < 1e-12  # beam 135 straight ahead
    fine = ladar(LadarConfig(resolution_deg=0.5))
    assert fine.n_beams == 541 and np.degrees(fine.fov) == pytest.approx(270.0)


def test_sick_lms_modes():
    half = sick_lms()
    assert half.n_beams == 361
    np.testing.assert_allclose(np.degrees(half.angles[[0, 180, 360]]), [-90, 0, 90])
    one = sick_lms(SickLmsConfig(resolution_deg=1.0, range_mode=SickRangeMode.M80))
    assert one.n_beams == 181 and one.max_range == 80.0
    assert half.max_range == 8.0
    with pytest.raises(ConfigError):
        sick_lms(SickLmsConfig(resolution_deg=0.7))


def test_custom_scanner():
    m = custom_scanner(CustomScannerConfig(fov_deg=90, resolution_deg=0.5, min_range=0.1,
                                           max_range=30.0))
    assert m.n_beams == 181
    np.testing.assert_allclose(np.degrees(m.angles[[0, -1]]), [-45, 45])
    full = custom_scanner(CustomScannerConfig(fov_deg=360, resolution_deg=1.0))
    assert full.n_beams == 360  # the beam at +180 deg would repeat -180 deg
    with pytest.raises(ConfigError):
        custom_scanner(CustomScannerConfig(fov_deg=0))
    with pytest.raises(ConfigError):
        custom_scanner(CustomScannerConfig(min_range=5.0, max_range=1.0))


def test_wrong_length_is_a_clear_error():
    m = urg04lx()
    with pytest.raises(ScanLengthError) as ei:
        m.scan(np.ones(681), time=4.0)
    assert ei.value.expected == 682 and ei.value.got == 681
    assert "682" in str(ei.value) and "681" in str(ei.value) and "urg04lx" in str(ei.value)
    assert isinstance(ei.value, CmlError)
    with pytest.raises(ScanLengthError):
        m.points(np.ones((3, 680)))


def test_nan_and_all_invalid():
    m = sick_lms(SickLmsConfig(resolution_deg=1.0))
    r = np.full(181, 3.0)
    r[::2] = np.nan
    scan = m.scan(r)
    assert scan.n_valid == 90
    assert np.all(np.isfinite(scan.points()))
    empty = m.scan(np.full(181, np.nan))
    assert empty.n_valid == 0 and empty.points(Frame.WORLD, (1, 2, 3)).shape == (0, 2)


def test_points_in_all_frames_match_geometry():
    mount = np.array([0.3, -0.1, 0.4])
    m = custom_scanner(CustomScannerConfig(fov_deg=180, resolution_deg=10.0), sensor=mount)
    r = np.linspace(1.0, 5.0, m.n_beams)
    scan = m.scan(r)
    pose = np.array([2.0, 1.0, -0.8])
    ps = scan.points()
    np.testing.assert_allclose(ps, np.stack([r * np.cos(m.angles), r * np.sin(m.angles)], -1))
    pr = scan.points("robot")
    pw = scan.points("world", pose)
    for k in range(m.n_beams):
        expect_w = geo.compose(geo.compose(pose, mount), np.array([ps[k, 0], ps[k, 1], 0.0]))
        np.testing.assert_allclose(pw[k], expect_w[:2], atol=1e-12)
        np.testing.assert_allclose(geo.inverse_transform_point(pose, pw[k]), pr[k], atol=1e-12)
    with pytest.raises(ConfigError):
        scan.points("world")
    with pytest.raises(ConfigError):
        scan.points("map")
    # batched conversion of many sweeps at once
    many = m.points(np.stack([r, 2 * r]))
    np.testing.assert_allclose(many[1], 2 * ps)


def test_scanner_from_mapping():
    m = scanner_from_mapping({"type": "laser", "model": "urg04lx", "rate_hz": 5,
                              "sigma_range": 0.02, "pose": [0.1, 0, 0]})
    assert m.n_beams == 682 and m.rate_hz == 5 and m.noise.sigma == 0.02
    np.testing.assert_allclose(m.sensor, [0.1, 0, 0])
    c = scanner_from_mapping({"model": "custom", "fov_deg": 120, "resolution_deg": 2,
                              "min_range": 0.1, "max_range": 12})
    assert c.n_beams == 61 and c.max_range == 12
    lad = scanner_from_mapping({"model": "ladar", "l_d": 0.2})
    np.testing.assert_allclose(lad.sensor, [-0.2, 0, 0])
    s = scanner_from_mapping({"model": "sick_lms", "resolution_deg": 1.0, "range_mode": "80m"})
    assert s.n_beams == 181 and s.max_range == 80
    with pytest.raises(ConfigError) as ei:
        scanner_from_mapping({"model": "velodyne"}, key="sensors[1]")
    assert ei.value.key == "sensors[1].model"
    with pytest.raises(ConfigError) as ei:
        scanner_from_mapping({"model": "urg04lx", "fov_deg": 90}, key="sensors[0]")
    assert ei.value.key == "sensors[0].fov_deg"
    with pytest.raises(ConfigError) as ei:
        scanner_from_mapping({"model": "custom", "resolution_deg": -1}, key="s")
    assert ei.value.key == "s.resolution_deg"


def test_range_noise_and_scan_validation():
    n = RangeNoise(0.01, 0.02)
    np.testing.assert_allclose(n.std([0.1, 2.0]), [0.01, 0.04])
    with pytest.raises(ConfigError):
        RangeNoise(-1.0)
    with pytest.raises(CmlError):
        Scan(0.0, np.zeros(3), np.zeros(4))
    s = Scan(0.0, np.array([0.0, 0.1]), np.array([1.0, 2.0]), max_range=1.5)
    assert s.valid.tolist() == [True, False]
