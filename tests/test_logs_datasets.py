"""Datasets register themselves and ``cml run`` reaches every one: ROS bags and the UCI
sonar ring on small inputs the tests write, and a dataset defined in one module here."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from cmlkernel import geometry as geo
from cmlkernel.cli import main
from cmlkernel.errors import ConfigError
from cmlkernel.pipeline import FilterConfig
from cmlkernel.types import Detections, GroundTruth, Measurement, MeasurementKind, Odometry
from sensors.logs import registry
from sensors.logs.command import RunOptions, stream_of, truth_figures
from sensors.logs.health import ClockMonitor
from sensors.logs.registry import DatasetSpec, InputKind, Reference, register_dataset

FIX = Path(__file__).parent / "fixtures" / "logs"
ROOM = (0.0, 8.0, 0.0, 6.0)  # x_min, x_max, y_min, y_max of a rectangular room (m)


def _room_ranges(pose: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Ranges from ``pose`` along ``angles`` (robot frame) to the walls of ROOM."""
    x0, x1, y0, y1 = ROOM
    a = pose[2] + angles
    c, s = np.cos(a), np.sin(a)
    with np.errstate(divide="ignore"):
        tx = np.where(c > 0, (x1 - pose[0]) / c, (x0 - pose[0]) / c)
        ty = np.where(s > 0, (y1 - pose[1]) / s, (y0 - pose[1]) / s)
    return np.minimum(np.where(np.isfinite(tx) & (tx > 0), tx, np.inf),
                      np.where(np.isfinite(ty) & (ty > 0), ty, np.inf))


def _poses(n: int = 25) -> list[np.ndarray]:
    """A drive through the room: along x, then a turn."""
    out = []
    for k in range(n):
        th = 0.0 if k < 15 else 0.08 * (k - 14)
        out.append(np.array([1.5 + 0.2 * min(k, 15) + 0.1 * max(0, k - 15) * math.cos(th),
                             2.0 + 0.1 * max(0, k - 15) * math.sin(th), th]))
    return out


def _write_room_bag(path: Path) -> Path:
    """A ROS 1 bag: nav_msgs/Odometry (exact poses) and a 181-beam LaserScan of the room
    at each pose, 0.5 s apart."""
    pytest.importorskip("rosbags", reason="the 'ros' extra (rosbags) is not installed")
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    Pose, Point, Quat = (T["geometry_msgs/msg/Pose"], T["geometry_msgs/msg/Point"],
                         T["geometry_msgs/msg/Quaternion"])
    PwC, TwC = T["geometry_msgs/msg/PoseWithCovariance"], T["geometry_msgs/msg/TwistWithCovariance"]
    Twist, V3 = T["geometry_msgs/msg/Twist"], T["geometry_msgs/msg/Vector3"]
    Odo, LS = T["nav_msgs/msg/Odometry"], T["sensor_msgs/msg/LaserScan"]
    angles = np.deg2rad(np.arange(-90.0, 90.5, 1.0))

    def hdr(t: float, frame: str):
        return Header(seq=0, stamp=Time(sec=int(t), nanosec=int(round((t % 1) * 1e9))),
                      frame_id=frame)

    with Writer(path) as w:
        oc = w.add_connection("/odom", Odo.__msgtype__, typestore=ts)
        sc = w.add_connection("/scan", LS.__msgtype__, typestore=ts)
        for k, p in enumerate(_poses()):
            t = 100.0 + 0.5 * k
            q = Quat(x=0.0, y=0.0, z=math.sin(p[2] / 2), w=math.cos(p[2] / 2))
            odo = Odo(header=hdr(t, "odom"), child_frame_id="base_link",
                      pose=PwC(pose=Pose(position=Point(x=p[0], y=p[1], z=0.0), orientation=q),
                               covariance=np.zeros(36)),
                      twist=TwC(twist=Twist(linear=V3(x=0.0, y=0.0, z=0.0),
                                            angular=V3(x=0.0, y=0.0, z=0.0)),
                                covariance=np.zeros(36)))
            w.write(oc, int(t * 1e9), ts.serialize_ros1(odo, Odo.__msgtype__))
            r = _room_ranges(p, angles).astype(np.float32)
            scan = LS(header=hdr(t + 0.01, "laser"), angle_min=float(angles[0]),
                      angle_max=float(angles[-1]), angle_increment=float(np.deg2rad(1.0)),
                      time_increment=0.0, scan_time=0.1, range_min=0.05, range_max=20.0,
                      ranges=r, intensities=np.zeros(0, dtype=np.float32))
            w.write(sc, int((t + 0.01) * 1e9), ts.serialize_ros1(scan, LS.__msgtype__))
    return path


def _summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def test_cml_run_reaches_a_ros_bag(tmp_path):
    bag = _write_room_bag(tmp_path / "room.bag")
    out = tmp_path / "out"
    assert main(["run", "--dataset", "rosbag", str(bag), "--out", str(out), "--no-plot",
                 "--no-progress"]) == 0
    s = _summary(out)
    assert s["dataset"] == "rosbag" and s["steps"] == 25
    assert s["n_features_mapped"] >= 3  # the room's walls as line features
    assert s["n_pairings"] > 40
    # the estimate follows the (exact) odometry: the bag's poses, relative to the first
    est = np.loadtxt(out / "trajectory.tum")
    poses = _poses()
    rel = np.array([geo.relative(poses[0], p) for p in poses])
    assert est.shape[0] == 25
    np.testing.assert_allclose(est[:, 1:3], rel[:, :2], atol=0.05)


def test_ros_bag_needs_its_file(capsys):
    assert main(["run", "--dataset", "rosbag", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "file" in err[0] and "rosbag" in err[0]


def test_cml_run_reaches_the_uci_sonar_ring(tmp_path):
    cfg = tmp_path / "ring4.yaml"
    cfg.write_text("reader: {n_sensors: 4, rate: 2.0}\n")
    out = tmp_path / "out"
    assert main(["run", "--dataset", "sonar_uci", str(FIX / "sonar" / "ring4.csv"),
                 "--config", str(cfg), "--out", str(out), "--no-plot", "--no-progress"]) == 0
    s = _summary(out)
    assert s["dataset"] == "sonar_uci" and s["steps"] == 3
    assert s["sonar"]["rings"] == 3
    # ring4.csv: 3 + 3 + 4 readings below the 5 m no-echo maximum
    assert s["sonar"]["returns"] == sum(
        sum(0.15 <= float(v) < 5.0 for v in line.split(",")[:4])
        for line in (FIX / "sonar" / "ring4.csv").read_text().splitlines()
        if line.strip() and not line.startswith("#"))


def test_sonar_ring_bad_rows_name_file_and_line(tmp_path, capsys):
    cfg = tmp_path / "ring4.yaml"
    cfg.write_text("reader: {n_sensors: 4}\n")
    bad = FIX / "sonar" / "ring4_bad.csv"
    assert main(["run", "--dataset", "sonar_uci", str(bad), "--config", str(cfg),
                 "--out", str(tmp_path / "o"), "--no-plot", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "ring4_bad.csv" in err[0] and "3" in err[0]
    assert not (tmp_path / "o" / "summary.json").exists()


# ---- a dataset of one's own, in one module (here: this test module) ----------------------


@dataclasses.dataclass(frozen=True)
class CornerRun:
    """Run configuration of the test dataset."""

    filter: FilterConfig = dataclasses.field(
        default_factory=lambda: FilterConfig(association="jcbb", initial_sigma_xy=0.01))
    run: RunOptions = dataclasses.field(default_factory=RunOptions)
    landmarks: int = 6


def _corner_events(path: Path, n_landmarks: int):
    """The 'corner' format: one line per step, ``t v w``; landmarks on a circle; the true
    pose every step."""
    marks = np.array([[6 * math.cos(a), 6 * math.sin(a)]
                      for a in np.linspace(0, 2 * math.pi, n_landmarks, endpoint=False)])
    pose = np.zeros(3)
    R = np.diag([0.02**2, np.deg2rad(0.5) ** 2])
    for line in path.read_text().split("\n"):
        if not line.strip():
            continue
        t, v, w = (float(x) for x in line.split())
        u = geo.unicycle_increment(v, w, 0.1)
        pose = geo.compose(pose, u)
        yield Odometry(u, np.diag([1e-4, 1e-4, 1e-5]), time=t)
        yield GroundTruth(t, pose.copy())
        ms = []
        for i, m in enumerate(marks):
            d = geo.transform_point(geo.inverse(pose), m)
            ms.append(Measurement(MeasurementKind.RANGE_BEARING,
                                  [float(np.hypot(*d)), float(np.arctan2(d[1], d[0]))], R,
                                  time=t, label=i))
        yield Detections(t, tuple(ms))


def _execute_corner(ctx):
    monitor = ClockMonitor(stream_of)
    res = ctx.run(monitor.watch(_corner_events(ctx.input_file(), ctx.config.landmarks)),
                  lambda ev: ev.measurements if isinstance(ev, Detections) else None)
    return truth_figures(res), res, {}, monitor.health(str(ctx.file))


@pytest.fixture
def corner_dataset(monkeypatch):
    monkeypatch.setattr(registry, "_REGISTRY", dict(registry._REGISTRY))
    registry.dataset_names()  # the built-in ones first
    return register_dataset(DatasetSpec(
        name="corner", help="the test's own format", config=CornerRun, default_config=None,
        expected="lines 't v w'", input=InputKind.FILE, reference=Reference.TRUTH,
        execute=_execute_corner))


def test_a_dataset_of_ones_own_is_one_module(tmp_path, corner_dataset):
    log = tmp_path / "corner.txt"
    log.write_text("".join(f"{0.1 * k:.1f} 1.0 0.15\n" for k in range(1, 101)))
    out = tmp_path / "out"
    assert main(["run", "--dataset", "corner", str(log), "--out", str(out), "--no-plot",
                 "--no-progress"]) == 0
    s = _summary(out)
    assert s["dataset"] == "corner" and s["steps"] == 100 and s["n_features_mapped"] == 6
    assert s["ate_rmse_m"] < 0.05 and s["n_truth_poses"] == 100
    assert (out / "config.yaml").read_text().count("landmarks: 6") == 1
    # input of another format: one line naming the file and what was expected
    empty = tmp_path / "empty.txt"
    empty.write_text("")
    assert main(["run", "--dataset", "corner", str(empty), "--out", str(tmp_path / "e"),
                 "--no-progress"]) == 2


def test_registry_refuses_unknown_and_twice_registered_names(corner_dataset):
    assert "corner" in registry.dataset_names()
    assert registry.dataset_names()[:6] == ["victoria-park", "utias", "carmen", "urg",
                                            "rosbag", "sonar_uci"]
    with pytest.raises(ConfigError, match="unknown dataset 'nope'"):
        registry.get_dataset("nope")
    twin = dataclasses.replace(corner_dataset, execute=json.loads)  # another module
    with pytest.raises(ConfigError, match="registered twice"):
        register_dataset(twin)
