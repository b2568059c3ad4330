"""``cml scanmatch``: CARMEN and URG logs written here from the simulated room, the
comparison outputs, bad input, and (when the shared data is present) the Intel log."""

from __future__ import annotations

import gzip
import json

import numpy as np
import pytest

from cmlkernel import geometry as geo
from cmlkernel.cli import main
from cmlkernel.outputs import read_tum
from sensors.logs.urg import UrgConfig
from sensors.sim.raycast import cast_rays
from tests.conftest import data_dir
from tests.test_scanmatch import ROOM

FIELDS = ("rpe_trans_m", "rpe_rot_deg", "scan_ms_median")


def circle_path(n: int) -> np.ndarray:
    """Robot poses on 3/4 of a 1.6 m circle around the pillar, heading along the path."""
    a = np.linspace(-np.pi / 2, np.pi, n)
    return np.stack([5.2 + 1.6 * np.cos(a), 3.2 + 1.6 * np.sin(a), a + np.pi / 2], -1)


def ranges_from(pose, angles, sensor=(0.0, 0.0, 0.0), max_range=8.0, rng=None):
    sp = geo.compose(np.asarray(pose, float), np.asarray(sensor, float))
    r = cast_rays(sp[:2], angles + sp[2], ROOM, max_range=max_range).ranges
    if rng is not None:
        r = r + rng.normal(0.0, 0.01, r.shape)
    return r


def write_carmen(path, n=40, dt=0.5, seed=0):
    """A "corrected" CARMEN log: FLASER lines with the true pose, an ODOM re-basing line
    with time stamp 0 after each, and raw odometry (1.5 deg/step bias, noise) between."""
    rng = np.random.default_rng(seed)
    truth = circle_path(n)
    angles = np.deg2rad(np.arange(-90, 90, 1.0))
    lines = ["# a simulated room", "PARAM robot_frontlaser_offset 0.0 nohost 0"]
    odo = truth[0].copy()
    for k, p in enumerate(truth):
        t = 1.0 + k * dt
        if k > 0:
            inc = geo.relative(truth[k - 1], p)
            inc = inc + np.array([rng.normal(0, 0.01), rng.normal(0, 0.01),
                                  np.deg2rad(1.5) + rng.normal(0, 0.005)])
            mid = geo.compose(odo, inc * 0.5)
            lines.append(f"ODOM {mid[0]:.6f} {mid[1]:.6f} {mid[2]:.6f} 0 0 0 {t - dt / 2:.6f} h "
                         f"{t - dt / 2:.6f}")
            odo = geo.compose(mid, geo.relative(inc * 0.5, inc))
            lines.append(f"ODOM {odo[0]:.6f} {odo[1]:.6f} {odo[2]:.6f} 0 0 0 {t:.6f} h {t:.6f}")
        r = ranges_from(p, angles, rng=rng)
        r = np.where(np.isfinite(r), r, 81.83)
        rs = " ".join(f"{v:.3f}" for v in r)
        pose = f"{p[0]:.6f} {p[1]:.6f} {p[2]:.6f}"
        lines.append(f"FLASER 180 {rs} {pose} {pose} {t:.6f} h {t:.6f}")
        lines.append(f"ODOM {pose} 0 0 0 0 h 0")
        odo = p.copy()
    with gzip.open(path, "wt") as fh:
        fh.write("\n".join(lines) + "\n")
    return truth


def write_urg(path, n=40, dt=0.1):
    """A URG rover log: 707 integers per line, ticks from the true wheel travel."""
    cfg = UrgConfig()
    truth = circle_path(n)
    angles = cfg.angles()
    mpt = cfg.metres_per_tick()
    left = right = 0.0
    rows = []
    for k, p in enumerate(truth):
        if k > 0:
            inc = geo.relative(truth[k - 1], p)
            th = inc[2]
            d = np.hypot(inc[0], inc[1]) * (th / 2 / np.sin(th / 2) if abs(th) > 1e-9 else 1.0)
            left += (d - th * cfg.half_axle) / mpt
            right += (d + th * cfg.half_axle) / mpt
        r = ranges_from(p, angles, sensor=(cfg.laser_x, 0.0, 0.0), max_range=cfg.max_range)
        mm = np.where(np.isfinite(r), np.rint(r * 1000), 0).astype(int)
        tok = [int(1e6 * (100.0 + k * dt)), 0, int(round(left)), int(round(right))] + [0] * 20
        tok += mm.tolist() + [0]
        rows.append(" ".join(map(str, tok)))
    path.write_text("\n".join(rows) + "\n")
    return truth


def test_compare_on_a_carmen_log_writes_everything(tmp_path, capsys):
    log = tmp_path / "room-corrected.log.gz"
    truth = write_carmen(log)
    out = tmp_path / "out"
    assert main(["scanmatch", str(log), "--compare", "--out", str(out)]) == 0
    for name in ("summary.json", "map.png", "trajectory.tum", "comparison.md", "overlay.png",
                 "config.yaml", "trajectory_odometry.tum"):
        assert (out / name).stat().st_size > 0, name
    s = json.loads((out / "summary.json").read_text())
    assert set(s["methods"]) == {"odometry", "icp", "dt_simplex", "dt_simplex_no_prediction"}
    for name, fig in s["methods"].items():
        for k in FIELDS:
            assert isinstance(fig[k], float), (name, k)
    m = s["methods"]
    # odometry carries a 1.5 deg/step bias: every matcher must beat it clearly (over the
    # 2-step pairs of the shared RPE the bias shows in rotation, over all pairs up to 10 s
    # also in translation)
    for name in ("icp", "dt_simplex", "dt_simplex_no_prediction"):
        assert m[name]["rpe_trans_m"] < m["odometry"]["rpe_trans_m"], name
        assert m[name]["rpe_all_pairs_trans_m"] < 0.2 * m["odometry"]["rpe_all_pairs_trans_m"]
        assert m[name]["rpe_rot_deg"] < 0.3 * m["odometry"]["rpe_rot_deg"], name
        assert m[name]["overlap_residual_m"] < m["odometry"]["overlap_residual_m"]
    assert m["dt_simplex"]["prediction"] == "field-of-view"
    assert m["dt_simplex_no_prediction"]["prediction"] == "off"
    assert m["odometry"]["rpe_rot_deg"] == pytest.approx(1.5 * 2, rel=0.3)  # 2 steps a pair
    # the main trajectory is the DT-simplex one, starting at the first reference pose
    t, p = read_tum(out / "trajectory.tum")
    assert len(t) == len(truth)
    np.testing.assert_allclose(p[0], truth[0], atol=1e-6)
    assert np.abs(p[:, :2] - truth[:, :2]).max() < 0.1
    table = (out / "comparison.md").read_text()
    assert table.count("\n| ") == 5 and "dt_simplex_no_prediction" in table
    assert "dt_simplex" in capsys.readouterr().out


def test_single_run_on_a_urg_log_has_no_reference(tmp_path):
    log = tmp_path / "rover.dat"
    truth = write_urg(log)
    out = tmp_path / "out"
    assert main(["scanmatch", str(log), "--method", "icp", "--out", str(out), "--no-plot"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["format"] == "urg" and s["reference"] is False
    assert s["rpe_trans_m"] is None and s["rpe_rot_deg"] is None
    assert s["method"] == "icp" and s["icp_variant"] == "point-to-line"
    assert s["matches"]["ok"] == len(truth) - 1
    assert s["scan_ms_median"] > 0
    # with exact ticks, the trajectory is right up to the start frame
    t, p = read_tum(out / "trajectory.tum")
    rel = geo.relative(p[0], p[-1])
    rel_true = geo.relative(truth[0], truth[-1])
    assert np.hypot(*(rel - rel_true)[:2]) < 0.05
    assert not (out / "map.png").exists()


def test_no_prediction_flag_and_config_file(tmp_path):
    log = tmp_path / "room.log.gz"
    write_carmen(log, n=12)
    cfg = tmp_path / "sm.yaml"
    cfg.write_text("dt_simplex:\n  cost: sum\nlocal_map:\n  scans: 1\n")
    out = tmp_path / "out"
    assert main(["scanmatch", str(log), "--no-prediction", "--config", str(cfg),
                 "--out", str(out), "--no-plot"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["prediction"] == "off" and s["method"] == "dt-simplex"
    saved = (out / "config.yaml").read_text()
    assert "cost: sum" in saved and "scans: 1" in saved and "mode: 'off'" in saved


def test_bad_input_exits_2_with_a_message(tmp_path, capsys):
    assert main(["scanmatch", str(tmp_path / "missing.log")]) == 2
    assert "missing.log" in capsys.readouterr().err
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("dt_simplex:\n  cost: median\n")
    log = tmp_path / "room.log.gz"
    write_carmen(log, n=3)
    assert main(["scanmatch", str(log), "--config", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "bad.yaml" in err and "dt_simplex.cost" in err
    bad = tmp_path / "broken.log"
    bad.write_text("ODOM 0 0 0 0 0 0 1.0 h 1.0\nFLASER 180 1 2 3\n")
    assert main(["scanmatch", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "broken.log:2" in capsys.readouterr().err


@pytest.mark.realdata
def test_intel_start_dt_simplex_beats_odometry(tmp_path):
    log = data_dir() / "carmen" / "intel-corrected.log.gz"
    if not log.exists():
        pytest.skip(f"Intel log not found at {log} (set CML_DATA)")
    out = tmp_path / "intel"
    assert main(["scanmatch", str(log), "--compare", "--max-scans", "60", "--no-plot",
                 "--out", str(out)]) == 0
    m = json.loads((out / "summary.json").read_text())["methods"]
    assert m["dt_simplex"]["rpe_trans_m"] < 0.22
    assert m["dt_simplex"]["rpe_trans_m"] < m["odometry"]["rpe_trans_m"]
    assert m["dt_simplex"]["rpe_rot_deg"] < m["odometry"]["rpe_rot_deg"]


def test_stride_keeps_every_nth_scan_and_composes_the_odometry(tmp_path):
    log = tmp_path / "rover.dat"
    write_urg(log, n=13)
    poses = {}
    for stride in (1, 3):
        out = tmp_path / f"s{stride}"
        assert main(["scanmatch", str(log), "--method", "odometry", "--stride", str(stride),
                     "--out", str(out), "--no-plot"]) == 0
        s = json.loads((out / "summary.json").read_text())
        assert s["n_scans"] == (13 if stride == 1 else 5) and s["stride"] == stride
        poses[stride] = read_tum(out / "trajectory.tum")
    np.testing.assert_allclose(poses[3][0], poses[1][0][::3])
    np.testing.assert_allclose(poses[3][1], poses[1][1][::3], atol=1e-6)
    assert main(["scanmatch", str(log), "--stride", "0", "--out", str(tmp_path / "x")]) == 2
