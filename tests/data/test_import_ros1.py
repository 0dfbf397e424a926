"""ROS 1 bag import: a circle driven by an F1TENTH car, written as a ROS 1 .bag with rosbags' own writer
(nav_msgs/Odometry at 50 Hz, ackermann_msgs/AckermannDriveStamped at 20 Hz, header stamps), imports as one run:
the poses at the grid's instants are the circle's to float precision, the heading comes back unwrapped from the
quaternion after two turns, the commands are held; a damaged .bag exits 2 in one line naming it."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag1 import Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from testbed.cli import main as cli
from testbed.data.dataset import load_dataset

EPOCH_NS = 1_600_000_000 * 10**9
"""When the drive began, ns since the epoch."""
RADIUS, SPEED = 2.0, 1.5  # m, m/s: the circle's yaw rate is SPEED / RADIUS
# The ROS 1 definitions (ros-drivers/ackermann_msgs), written here independently of the importer.
ACKERMANN = {
    "ackermann_msgs/msg/AckermannDrive": "float32 steering_angle\nfloat32 steering_angle_velocity\n"
    "float32 speed\nfloat32 acceleration\nfloat32 jerk\n",
    "ackermann_msgs/msg/AckermannDriveStamped": "Header header\nAckermannDrive drive\n",
}
MAPPING = """vehicle = "f1tenth"
rate_hz = 50.0
[[files]]
glob = "bags/*.bag"
topic = "/odom"
columns = { x = "pose.pose.position.x", y = "pose.pose.position.y", theta = "yaw(pose.pose.orientation)", \
v = "twist.twist.linear.x", omega = "twist.twist.angular.z" }
[[files]]
glob = "bags/*.bag"
topic = "/drive"
columns = { speed_cmd = "drive.speed", delta_cmd = "drive.steering_angle" }
"""


def _pose(t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x, y, yaw) on the circle at ``t`` s: counterclockwise from the origin, heading +x at first."""
    yaw = SPEED / RADIUS * t
    return RADIUS * np.sin(yaw), RADIUS * (1 - np.cos(yaw)), yaw


def _write_bag(path: Path, seconds: float) -> dict[str, np.ndarray]:
    """The drive as a ROS 1 bag; returns each topic's stamps (s after the start) and the commands sent."""
    store = get_typestore(Stores.ROS1_NOETIC)
    for name, text in ACKERMANN.items():
        store.register(get_types_from_msg(text, name))
    T = store.types
    odom_t, drive_t = np.arange(0.0, seconds, 0.02), np.arange(0.0, seconds, 0.05)
    commands = np.column_stack([SPEED + 0.1 * np.sin(drive_t), 0.16 + 0.01 * np.cos(3 * drive_t)])
    commands = commands.astype(np.float32).astype(float)  # as float32 fields hold them

    def header(seq: int, t: float) -> object:
        ns = EPOCH_NS + round(t * 1e9)
        stamp = T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
        return T["std_msgs/msg/Header"](seq=seq, stamp=stamp, frame_id="odom")

    x, y, yaw = _pose(odom_t)
    vector, messages = T["geometry_msgs/msg/Vector3"], []
    for k, t in enumerate(odom_t):
        q = T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw[k] / 2), w=math.cos(yaw[k] / 2))
        pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=x[k], y=y[k], z=0.0), orientation=q)
        twist = T["geometry_msgs/msg/Twist"](
            linear=vector(x=SPEED, y=0.0, z=0.0), angular=vector(x=0.0, y=0.0, z=SPEED / RADIUS)
        )
        odom = T["nav_msgs/msg/Odometry"](
            header=header(k, t),
            child_frame_id="base_link",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36)),
        )
        messages.append((t, "/odom", odom))
    for k, t in enumerate(drive_t):
        fields = dict.fromkeys(["steering_angle_velocity", "acceleration", "jerk"], 0.0)
        drive = T["ackermann_msgs/msg/AckermannDrive"](speed=commands[k, 0], steering_angle=commands[k, 1], **fields)
        messages.append((t, "/drive", T["ackermann_msgs/msg/AckermannDriveStamped"](header=header(k, t), drive=drive)))
    with Writer(path) as writer:
        types = {"/odom": "nav_msgs/msg/Odometry", "/drive": "ackermann_msgs/msg/AckermannDriveStamped"}
        topics = {topic: writer.add_connection(topic, msgtype, typestore=store) for topic, msgtype in types.items()}
        for t, topic, message in sorted(messages, key=lambda m: (m[0], m[1])):
            connection = topics[topic]
            writer.write(connection, EPOCH_NS + round(t * 1e9), store.serialize_ros1(message, connection.msgtype))
    return {"odom": odom_t, "drive": drive_t, "commands": commands}


def test_a_ros1_bag_imports_as_one_run(tmp_path: Path) -> None:
    (tmp_path / "bags").mkdir()
    sent = _write_bag(tmp_path / "bags" / "circle.bag", seconds=20.0)  # 15 rad: more than two turns
    (tmp_path / "mapping.toml").write_text(MAPPING)
    assert cli.main(["import", str(tmp_path / "mapping.toml"), "--out", str(tmp_path / "data")]) == 0
    (run,) = load_dataset(tmp_path / "data")
    bag = tmp_path / "bags" / "circle.bag"
    assert run.run_id == "circle" and run.meta["import"]["files"] == [f"{bag}:/odom", f"{bag}:/drive"]
    assert run.dt == pytest.approx(0.02) and run.meta["import"]["theta"] == "unwrapped"
    x, y, yaw = _pose(run.t)  # the grid starts at the first stamp, the bag's start; odom is on the grid
    np.testing.assert_allclose(run.states[:, 0], x, atol=1e-9)
    np.testing.assert_allclose(run.states[:, 1], y, atol=1e-9)
    np.testing.assert_allclose(run.states[:, 2], yaw, atol=1e-9)
    assert run.states[-1, 2] > 4 * math.pi
    np.testing.assert_allclose(run.states[:, 3:5], [[SPEED, SPEED / RADIUS]] * len(run.t), atol=1e-12)
    held = np.searchsorted(sent["drive"], run.t + 1e-9, side="right") - 1
    np.testing.assert_array_equal(run.inputs, sent["commands"][held])


def test_a_damaged_ros1_bag_exits_2_naming_it(tmp_path: Path, capsys) -> None:
    (tmp_path / "bags").mkdir()
    _write_bag(tmp_path / "bags" / "whole.bag", seconds=1.0)
    damaged = tmp_path / "bags" / "circle.bag"
    damaged.write_bytes((tmp_path / "bags" / "whole.bag").read_bytes()[:5000])  # cut off while recording
    (tmp_path / "bags" / "whole.bag").unlink()
    (tmp_path / "mapping.toml").write_text(MAPPING)
    assert cli.main(["import", str(tmp_path / "mapping.toml"), "--out", str(tmp_path / "data")]) == 2
    err = capsys.readouterr().err
    assert f"{damaged}: cannot read it as a ROS 1 bag" in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "data").exists()
