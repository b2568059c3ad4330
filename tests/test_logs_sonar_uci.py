"""UCI sonar ring reader: ring geometry, no-echo readings, malformed rows, real file."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from cmlkernel.errors import DataFormatError
from sensors.logs.common import Reason
from sensors.logs.sonar_uci import UciSonarConfig, UciSonarReader

FIX = Path(__file__).parent / "fixtures" / "logs" / "sonar"


def test_ring_geometry_is_clockwise_from_the_front():
    poses = UciSonarConfig().sensor_poses()
    assert poses.shape == (24, 3)
    np.testing.assert_allclose(poses[0], [0.29, 0, 0], atol=1e-12)
    # transducer 7 (index 6) is 90 degrees clockwise: the robot's right
    np.testing.assert_allclose(poses[6], [0, -0.29, -np.pi / 2], atol=1e-12)
    np.testing.assert_allclose(np.hypot(poses[:, 0], poses[:, 1]), 0.29)
    ccw = UciSonarConfig(clockwise=False, n_sensors=4).sensor_poses()
    np.testing.assert_allclose(ccw[1, 2], np.pi / 2)


def test_fixture_rows():
    cfg = UciSonarConfig(n_sensors=4, rate=2.0)
    rows = list(UciSonarReader(FIX / "ring4.csv", config=cfg).rows())
    assert [lab for _, lab in rows] == ["Move-Forward", "Move-Forward", "Sharp-Right-Turn"]
    s = rows[0][0]
    assert [r[0].time for r in rows] == [0.0, 0.5, 1.0]
    np.testing.assert_allclose(s.ranges, [0.5, 0.6, 5.0, 0.7])
    assert s.valid.tolist() == [True, True, False, True]  # 5.0 is the no-echo maximum
    assert s.sensors is not None and s.sensors.shape == (4, 3)


def test_fixture_malformed_rows():
    cfg = UciSonarConfig(n_sensors=4)
    with pytest.raises(DataFormatError) as ei:
        list(UciSonarReader(FIX / "ring4_bad.csv", config=cfg).events())
    assert ei.value.line == 3 and "negative" in str(ei.value)
    r = UciSonarReader(FIX / "ring4_bad.csv", config=cfg, skip_bad_lines=True)
    assert len(list(r.events())) == 3
    assert r.stats[Reason.BAD_LINE] == 2 and "ring4_bad.csv:4" in r.stats.examples[1]


def test_real_first_rows(real_data):
    p = real_data / "sonar_ring_uci" / "sensor_readings_24.csv"
    if not p.exists():
        pytest.skip(f"UCI sonar data not found at {p}")
    rows = list(itertools.islice(UciSonarReader(p).rows(), 3))
    s, label = rows[0]
    assert label == "Slight-Right-Turn" and len(s) == 24
    assert s.ranges[0] == pytest.approx(0.438) and s.ranges[23] == pytest.approx(0.429)
    assert not s.valid[4] and not s.valid[6]  # the 5.000 readings
    assert rows[1][0].time == pytest.approx(1 / 9)
