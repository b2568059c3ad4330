"""ROS bag reader on small bags the test writes itself with ``rosbags`` (ROS 1 and ROS 2)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cmlkernel import geometry as geo
from cmlkernel.errors import ConfigError, DataFormatError
from cmlkernel.types import Odometry
from sensors.laser import Scan
from sensors.logs.rosbag import RosbagConfig, RosbagReader, yaw_from_quaternion

rosbags = pytest.importorskip("rosbags", reason="the 'ros' extra (rosbags) is not installed")

POSES = [(0.0, 0.0, 0.0), (0.5, 0.1, 0.2), (1.0, 0.3, 0.5), (1.2, 0.9, 1.4)]


def _write_bag(path, ros2: bool, odom_topics=("/odom",)):
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
    T = ts.types
    Time = T["builtin_interfaces/msg/Time"]
    Header = T["std_msgs/msg/Header"]
    hdr = (
        (lambda s, n, f: Header(stamp=Time(sec=s, nanosec=n), frame_id=f))
        if ros2
        else (lambda s, n, f: Header(seq=0, stamp=Time(sec=s, nanosec=n), frame_id=f))
    )
    Pose = T["geometry_msgs/msg/Pose"]
    Point = T["geometry_msgs/msg/Point"]
    Quat = T["geometry_msgs/msg/Quaternion"]
    PwC = T["geometry_msgs/msg/PoseWithCovariance"]
    Twist = T["geometry_msgs/msg/Twist"]
    TwC = T["geometry_msgs/msg/TwistWithCovariance"]
    V3 = T["geometry_msgs/msg/Vector3"]
    Odo = T["nav_msgs/msg/Odometry"]
    LS = T["sensor_msgs/msg/LaserScan"]

    def odo(k, x, y, th):
        q = Quat(x=0.0, y=0.0, z=math.sin(th / 2), w=math.cos(th / 2))
        return Odo(
            header=hdr(10 + k, 0, "odom"),
            child_frame_id="base_link",
            pose=PwC(
                pose=Pose(position=Point(x=x, y=y, z=0.0), orientation=q), covariance=np.zeros(36)
            ),
            twist=TwC(
                twist=Twist(linear=V3(x=0.0, y=0.0, z=0.0), angular=V3(x=0.0, y=0.0, z=0.0)),
                covariance=np.zeros(36),
            ),
        )

    def scan(k):
        r = np.array([1.0, 2.0, np.inf, 0.05, 3.0], dtype=np.float32)
        return LS(
            header=hdr(10 + k, 500_000_000, "laser"),
            angle_min=-1.0,
            angle_max=1.0,
            angle_increment=0.5,
            time_increment=0.0,
            scan_time=0.1,
            range_min=0.1,
            range_max=10.0,
            ranges=r,
            intensities=np.zeros(0, dtype=np.float32),
        )

    if ros2:
        from rosbags.rosbag2 import Writer

        writer = Writer(path, version=8)
    else:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
    with writer:
        oc = [writer.add_connection(t, Odo.__msgtype__, typestore=ts) for t in odom_topics]
        sc = writer.add_connection("/scan", LS.__msgtype__, typestore=ts)
        for k, p in enumerate(POSES):
            for c in oc:
                writer.write(
                    c,
                    (10 + k) * 10**9,
                    ts.serialize_cdr(odo(k, *p), Odo.__msgtype__)
                    if ros2
                    else ts.serialize_ros1(odo(k, *p), Odo.__msgtype__),
                )
            writer.write(
                sc,
                (10 + k) * 10**9 + 500_000_000,
                ts.serialize_cdr(scan(k), LS.__msgtype__)
                if ros2
                else ts.serialize_ros1(scan(k), LS.__msgtype__),
            )
    return path


@pytest.mark.parametrize("ros2", [False, True], ids=["ros1", "ros2"])
def test_bag_yields_scans_and_odometry_increments(tmp_path, ros2):
    path = _write_bag(tmp_path / ("b" if ros2 else "b.bag"), ros2)
    cfg = RosbagConfig(laser_pose=(0.2, 0.0, 0.0))
    ev = list(RosbagReader(path, cfg).events())
    # the first odometry message only sets the reference pose
    assert [type(e).__name__ for e in ev] == ["Scan"] + ["Odometry", "Scan"] * 3
    assert [e.time for e in ev] == sorted(e.time for e in ev)
    odo = [e for e in ev if isinstance(e, Odometry)]
    scans = [e for e in ev if isinstance(e, Scan)]
    assert len(odo) == 3 and len(scans) == 4
    assert [o.time for o in odo] == [11.0, 12.0, 13.0]
    # increments compose back to the last pose
    p = np.array(POSES[0])
    for o in odo:
        p = geo.compose(p, o.delta)
        assert np.all(np.linalg.eigvalsh(o.cov) > 0)
    np.testing.assert_allclose(geo.pose_difference(p, POSES[-1]), 0, atol=1e-6)
    s = scans[0]
    assert s.time == pytest.approx(10.5) and s.sensor_id == "/scan"
    np.testing.assert_allclose(s.angles, [-1.0, -0.5, 0.0, 0.5, 1.0])
    assert s.valid.tolist() == [True, True, False, False, True]  # inf and < range_min
    np.testing.assert_allclose(s.sensor, [0.2, 0, 0])


def test_yaw_from_quaternion():
    for th in (-3.0, -0.5, 0.0, 1.2, 3.1):
        assert yaw_from_quaternion(0, 0, math.sin(th / 2), math.cos(th / 2)) == pytest.approx(th)


def test_topic_selection_errors(tmp_path):
    path = _write_bag(tmp_path / "two.bag", False, odom_topics=("/odom", "/odom_filtered"))
    with pytest.raises(ConfigError, match="several odometry topics"):
        list(RosbagReader(path).events())
    ev = list(RosbagReader(path, RosbagConfig(odom_topic="/odom_filtered")).events())
    assert sum(isinstance(e, Odometry) for e in ev) == 3
    with pytest.raises(ConfigError, match="/nope"):
        list(RosbagReader(path, RosbagConfig(odom_topic="/odom", scan_topics=("/nope",))).events())


def test_unreadable_bag(tmp_path):
    p = tmp_path / "junk.bag"
    p.write_bytes(b"this is not a bag")
    with pytest.raises(DataFormatError, match="junk.bag"):
        list(RosbagReader(p).events())
    with pytest.raises(DataFormatError, match="does not exist"):
        RosbagReader(tmp_path / "missing.bag")
