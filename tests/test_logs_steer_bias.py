"""Steering-bias estimation on Victoria Park logs: the increments' Jacobians with respect
to a steering offset, their compounding, the configuration and a run with the bias state."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cmlkernel import geometry as geo
from cmlkernel.cli import main
from cmlkernel.errors import ConfigError
from cmlkernel.types import Odometry
from sensors.logs.command import Dataset, MotionAccumulator, load_run_config
from sensors.logs.victoria_park import (
    STEER_BIAS,
    CarModel,
    SteerBiasConfig,
    VictoriaParkConfig,
    VictoriaParkReader,
)

FIX = Path(__file__).parent / "fixtures" / "logs"


def _synthetic_log(folder: Path, seed: int = 0, gain: float = 1.0) -> Path:
    """A 3 s log at 40 Hz with varying speed and steering (times ``gain``), scans at
    irregular times."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    t = 1.0 + 0.025 * np.arange(120)
    speed = 2.0 + rng.uniform(-1, 1, t.size)
    steer = gain * (0.3 * np.sin(t * 2.0) + rng.normal(0, 0.02, t.size))
    np.savetxt(folder / "inputs.dat", np.column_stack([t, speed, steer]), fmt="%.12f")
    ts = np.sort(rng.uniform(1.01, 3.9, 15))
    one = np.ones_like(ts)
    meas = np.column_stack([ts, 10.0 * one, 1.5 * one, 0.3 * one])
    np.savetxt(folder / "measurements.dat", meas, fmt="%.6f")
    tg = np.array([1.3, 2.2, 3.3])
    np.savetxt(folder / "gps.dat", np.column_stack([tg, tg, 0 * tg]), fmt="%.6f")
    return folder


def _odometry(folder: Path, offset: float, estimate: bool, compound: bool, block: int,
              scale: bool = False, lateral: bool = False, b: float = 0.5):
    cfg = VictoriaParkConfig(steer_offset=offset, block=block, car=CarModel(b=b),
                             steer_bias=SteerBiasConfig(estimate=estimate, scale=scale,
                                                        lateral=lateral))
    return [e for e in VictoriaParkReader(folder, cfg).events(compound=compound)
            if isinstance(e, Odometry)]


@pytest.mark.parametrize("compound", [True, False])
@pytest.mark.parametrize("block", [7, 2048])
def test_steer_jacobian_matches_finite_differences(tmp_path, compound, block):
    folder = _synthetic_log(tmp_path / "vp")
    off, eps = 0.01, 1e-6
    odo = _odometry(folder, off, True, compound, block)
    plus = _odometry(folder, off + eps, False, compound, block)
    minus = _odometry(folder, off - eps, False, compound, block)
    assert len(odo) == len(plus) == len(minus) > 10
    for o, p, m in zip(odo, plus, minus, strict=True):
        G = o.extra_jacobians[STEER_BIAS]
        assert G.shape == (3, 1)
        num = geo.pose_difference(p.delta, m.delta) / (2 * eps)
        np.testing.assert_allclose(G[:, 0], num, rtol=1e-5, atol=1e-9)
    # the increments themselves do not depend on the option
    for o, p in zip(odo, _odometry(folder, off, False, compound, block), strict=True):
        assert p.extra_jacobians is None
        np.testing.assert_array_equal(o.delta, p.delta)
        np.testing.assert_array_equal(o.cov, p.cov)
    # compounded: the Jacobians sum up over the whole stretch (not only the last input)
    if compound:
        assert max(abs(o.extra_jacobians[STEER_BIAS][2, 0]) for o in odo) > 0.05


@pytest.mark.parametrize("compound", [True, False])
def test_steer_gain_jacobian_matches_finite_differences(tmp_path, compound):
    eps = 1e-6
    odo = _odometry(_synthetic_log(tmp_path / "a"), 0.01, True, compound, 7, scale=True)
    plus = _odometry(_synthetic_log(tmp_path / "p", gain=1 + eps), 0.01, False, compound, 7)
    minus = _odometry(_synthetic_log(tmp_path / "m", gain=1 - eps), 0.01, False, compound, 7)
    for o, p, m in zip(odo, plus, minus, strict=True):
        G = o.extra_jacobians[STEER_BIAS]
        assert G.shape == (3, 2)
        num = geo.pose_difference(p.delta, m.delta) / (2 * eps)
        np.testing.assert_allclose(G[:, 1], num, rtol=1e-4, atol=1e-8)


@pytest.mark.parametrize("compound", [True, False])
@pytest.mark.parametrize("scale", [True, False])
def test_lateral_offset_jacobian_matches_finite_differences(tmp_path, compound, scale):
    eps = 1e-5
    folder = _synthetic_log(tmp_path / "vp")
    odo = _odometry(folder, 0.01, True, compound, 7, scale=scale, lateral=True)
    plus = _odometry(folder, 0.01, False, compound, 7, b=0.5 + eps)
    minus = _odometry(folder, 0.01, False, compound, 7, b=0.5 - eps)
    steer_only = _odometry(folder, 0.01, True, compound, 7, scale=scale)
    for o, p, m, s in zip(odo, plus, minus, steer_only, strict=True):
        G = o.extra_jacobians[STEER_BIAS]
        assert G.shape == (3, 3 if scale else 2)
        num = geo.pose_difference(p.delta, m.delta) / (2 * eps)
        np.testing.assert_allclose(G[:, -1], num, rtol=1e-5, atol=1e-9)
        # the steering columns come first and are unchanged
        np.testing.assert_allclose(G[:, :-1], s.extra_jacobians[STEER_BIAS], rtol=1e-12,
                                   atol=1e-15)
    # a turning car: the lateral offset moves the laser point along its heading
    assert max(abs(o.extra_jacobians[STEER_BIAS][0, -1]) for o in odo) > 1e-3


def test_lateral_offset_needs_the_laser_origin():
    with pytest.raises(ConfigError, match="origin 'laser'") as e:
        VictoriaParkConfig(origin="rear_axle", steer_bias=SteerBiasConfig(estimate=True,
                                                                          lateral=True))
    assert e.value.key == "steer_bias.lateral"


def test_accumulated_jacobians_match_finite_differences():
    rng = np.random.default_rng(4)
    parts = [(rng.normal(size=3) * [0.5, 0.05, 0.2], rng.normal(size=(3, 1))) for _ in range(6)]

    def compounded(b: float) -> np.ndarray:
        d = np.zeros(3)
        for u, G in parts:
            d = geo.compose(d, u + G[:, 0] * b)
        return d

    acc = MotionAccumulator()
    for k, (u, G) in enumerate(parts):
        ex = {STEER_BIAS: G} if k != 2 else None  # an increment without the dependence
        if k == 2:
            parts[k] = (u, np.zeros((3, 1)))
        acc.add(Odometry(u, np.eye(3) * 1e-4, float(k), extra_jacobians=ex))
    out = acc.take({STEER_BIAS: 7})
    assert set(out.extra_jacobians) == {7}
    eps = 1e-6
    num = geo.pose_difference(compounded(eps), compounded(-eps)) / (2 * eps)
    np.testing.assert_allclose(out.extra_jacobians[7][:, 0], num, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(out.delta, compounded(0.0), atol=1e-12)


def test_config_keys_are_validated(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("reader:\n  steer_bias:\n    sigma: 0.01\n")
    with pytest.raises(ConfigError) as e:
        load_run_config(Dataset.VICTORIA_PARK, bad)
    assert "reader.steer_bias.sigma" in str(e.value)
    bad.write_text("reader:\n  steer_bias:\n    estimate: true\n    sigma0: 0.0\n")
    with pytest.raises(ConfigError) as e:
        load_run_config(Dataset.VICTORIA_PARK, bad)
    assert "sigma0" in str(e.value)
    with pytest.raises(ConfigError):
        SteerBiasConfig(random_walk=-1.0)


def test_run_with_the_bias_state_reports_it(tmp_path):
    folder = _synthetic_log(tmp_path / "vp", seed=2)
    cfg = tmp_path / "bias.yaml"
    cfg.write_text("reader:\n  steer_bias:\n    estimate: true\n    sigma0: 0.01\n"
                   "    random_walk: 0.001\n")
    out = tmp_path / "o"
    code = main(["run", "--dataset", "victoria-park", "--data-dir", str(folder), "--config",
                 str(cfg), "--out", str(out), "--no-progress", "--no-plot"])
    assert code == 0
    s = json.loads((out / "summary.json").read_text())
    b = s["parameters"][STEER_BIAS]
    assert len(b["mean"]) == len(b["sigma"]) == 1
    # unobserved (one tree straight ahead): the random walk only widens the prior
    assert b["sigma"][0] > 0.01
    assert np.isfinite(b["mean"][0])
    # without the option no parameter is reported
    code = main(["run", "--dataset", "victoria-park", "--data-dir", str(folder), "--out",
                 str(tmp_path / "o2"), "--no-progress", "--no-plot"])
    assert code == 0
    assert "parameters" not in json.loads((tmp_path / "o2" / "summary.json").read_text())
