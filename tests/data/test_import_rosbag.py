"""ROS 2 bag import: a simulated run written as a rosbag2 directory (sqlite3) and as a single .mcap file
(nav_msgs Odometry at ~50 Hz and ackermann_msgs AckermannDriveStamped at ~30 Hz with jittered header stamps, and a
type only the bag defines, stamped by the bag's log time) imports as one run per bag: poses, speed and the measured
steering angle match the run to interpolation error, the heading comes back unwrapped from the quaternion, the
commands are held; a missing topic, a wrong field path, a non-numeric field or an unreadable bag exits 2 in one line
naming the bag and the field and writes nothing."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from testbed.cli import main as cli
from testbed.data.dataset import load_dataset
from testbed.driving.maneuvers import make_maneuver
from testbed.driving.simulate import simulate
from testbed.plants.registry import make_plant

EPOCH_NS = 1_700_000_000 * 10**9
"""The wall-clock time of the run's start: bags are stamped in nanoseconds since the epoch."""
# The standard definitions (ros-drivers/ackermann_msgs), written here independently of the importer's copy.
ACKERMANN = {
    "ackermann_msgs/msg/AckermannDrive": "float32 steering_angle\nfloat32 steering_angle_velocity\n"
    "float32 speed\nfloat32 acceleration\nfloat32 jerk\n",
    "ackermann_msgs/msg/AckermannDriveStamped": "std_msgs/Header header\nAckermannDrive drive\n",
}
STEERING = ("testbed_msgs/msg/SteeringAngle", "float32 angle\n")  # no header: its time is when the bag logged it
VEHICLE, COMMANDS = "f1tenth", {"speed_cmd": "drive.speed", "delta_cmd": "drive.steering_angle"}  # the run's inputs
MAPPING = f"""vehicle = "{VEHICLE}"
rate_hz = 50.0
[[files]]
glob = "bags/*"
topic = "/odom"
columns = {{ x = "pose.pose.position.x", y = "pose.pose.position.y", theta = "yaw(pose.pose.orientation)", \
v = "twist.twist.linear.x", omega = "twist.twist.angular.z" }}
[[files]]
glob = "bags/*"
topic = "/drive"
columns = {{ {", ".join(f'{signal} = "{field}"' for signal, field in COMMANDS.items())} }}
[[files]]
glob = "bags/*"
topic = "/steering"
columns = {{ delta = "angle" }}
units = {{ delta = "deg" }}
"""


def _stamps(n: int, period: float, rng: np.random.Generator) -> np.ndarray:
    """``n`` header stamps (ns since the epoch) every ``period`` s from 0.1 s, each jittered by up to a fifth of the
    period."""
    nominal = 0.1 + np.arange(n) * period + rng.uniform(-0.2, 0.2, n) * period
    return EPOCH_NS + np.round(nominal * 1e9).astype(np.int64)


def _write_bag(path: Path, run, seed: int, *, storage: StoragePlugin) -> dict[str, np.ndarray]:
    """``run`` as a bag at ``path``: per topic its stamps (s after the bag's first logged message, as the importer
    counts), ``"start"`` (the bag's first logged message, s after the run's start) and ``"commands"`` (those sent on
    /drive, as float32, shape ``(n, 2)``)."""
    store = get_typestore(Stores.ROS2_HUMBLE)
    for name, text in [*ACKERMANN.items(), STEERING]:
        store.register(get_types_from_msg(text, name))
    T = store.types
    rng = np.random.default_rng(seed)
    span = run.t[-1] - 0.2
    stamps = {"odom": _stamps(int(span * 50), 0.02, rng), "drive": _stamps(int(span * 30), 1 / 30, rng)}
    stamps["steering"] = _stamps(int(span * 50), 0.02, rng)  # logged at once; the others 3 ms, 1 ms after
    logged = {"odom": stamps["odom"] + 3_000_000, "drive": stamps["drive"] + 1_000_000, "steering": stamps["steering"]}
    origin = min(int(s[0]) for s in logged.values())
    sim_t = {name: (s - EPOCH_NS) / 1e9 for name, s in stamps.items()}  # s after the run's start
    x, y, theta, v, omega = (np.interp(sim_t["odom"], run.t, run.states[:, k]) for k in range(5))
    angle = np.degrees(np.interp(sim_t["steering"], run.t, run.states[:, 5]))
    commands = np.float32(run.inputs[np.searchsorted(run.t, sim_t["drive"], side="right") - 1]).astype(float)
    vector = T["geometry_msgs/msg/Vector3"]

    def header(ns: int) -> object:
        stamp = T["builtin_interfaces/msg/Time"](sec=int(ns // 10**9), nanosec=int(ns % 10**9))
        return T["std_msgs/msg/Header"](stamp=stamp, frame_id="odom")

    messages = {"odom": [], "drive": [], "steering": [T[STEERING[0]](angle=a) for a in angle]}
    for k, ns in enumerate(stamps["odom"]):
        q = T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(theta[k] / 2), w=math.cos(theta[k] / 2))
        pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=x[k], y=y[k], z=0.0), orientation=q)
        twist = T["geometry_msgs/msg/Twist"](
            linear=vector(x=v[k], y=0.0, z=0.0), angular=vector(x=0.0, y=0.0, z=omega[k])
        )
        messages["odom"].append(
            T["nav_msgs/msg/Odometry"](
                header=header(ns),
                child_frame_id="base_link",
                pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
                twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36)),
            )
        )
    zeros = dict.fromkeys(["steering_angle", "steering_angle_velocity", "speed", "acceleration", "jerk"], 0.0)
    for k, ns in enumerate(stamps["drive"]):
        sent = {field.removeprefix("drive."): commands[k, i] for i, field in enumerate(COMMANDS.values())}
        drive = T["ackermann_msgs/msg/AckermannDrive"](**{**zeros, **sent})
        messages["drive"].append(T["ackermann_msgs/msg/AckermannDriveStamped"](header=header(ns), drive=drive))
    with Writer(path, version=Writer.VERSION_LATEST, storage_plugin=storage) as writer:
        types = {"odom": "nav_msgs/msg/Odometry", "drive": "ackermann_msgs/msg/AckermannDriveStamped"}
        topics = {
            name: writer.add_connection(f"/{name}", types.get(name, STEERING[0]), typestore=store) for name in stamps
        }
        order = sorted((int(ns), name, k) for name, times in logged.items() for k, ns in enumerate(times))
        for ns, name, k in order:
            writer.write(topics[name], ns, store.serialize_cdr(messages[name][k], topics[name].msgtype))
    seen = {name: (s - origin) / 1e9 for name, s in stamps.items()}  # header stamps; steering's: its log time
    return {**seen, "start": np.array((origin - EPOCH_NS) / 1e9), "commands": commands}


@pytest.fixture(scope="module")
def bags(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, object, dict[str, dict[str, np.ndarray]]]:
    """An F1TENTH skidpad run (8 s, nearly two turns, so the bags' yaw wraps; a foot on the speed command, so the
    commands change every step) as bags/run_a (a rosbag2 directory, sqlite3) and bags/run_b.mcap (a single file),
    with different jitter; a stray file beside them is no bag."""
    root = tmp_path_factory.mktemp("rosbags")
    maneuver = make_maneuver("skidpad", {"speed_mps": 1.5, "delta": 0.3, "foot_noise": 0.2})
    run = simulate(make_plant("kinematic-bicycle", vehicle=VEHICLE), maneuver, duration_s=8.0, seed=3)
    (root / "bags").mkdir()
    sent = {"run_a": _write_bag(root / "bags" / "run_a", run, 1, storage=StoragePlugin.SQLITE3)}
    sent["run_b"] = _write_bag(root / "mcap_dir", run, 2, storage=StoragePlugin.MCAP)
    (mcap,) = (root / "mcap_dir").glob("*.mcap")
    shutil.move(mcap, root / "bags" / "run_b.mcap")
    (root / "bags" / "notes.txt").write_text("not a bag")
    (root / "mapping.toml").write_text(MAPPING)
    return root, run, sent


def test_bags_import_one_run_each_resampled_unwrapped_and_held(bags, tmp_path: Path) -> None:
    root, run, sent = bags
    assert cli.main(["import", str(root / "mapping.toml"), "--out", str(tmp_path / "data")]) == 0
    data = load_dataset(tmp_path / "data")
    assert sorted(r.run_id for r in data) == ["run_a", "run_b"]
    for run_id, bag in [("run_a", root / "bags" / "run_a"), ("run_b", root / "bags" / "run_b.mcap")]:
        imported, stamps = data[run_id], sent[run_id]
        choices = imported.meta["import"]
        assert choices["files"] == [f"{bag}:/odom", f"{bag}:/drive", f"{bag}:/steering"]
        resampled = choices["resampled"]
        assert imported.dt == pytest.approx(0.02) and resampled["rate_hz"] == pytest.approx(50.0)
        assert resampled["start_s"] == max(stamps[name][0] for name in ("odom", "drive", "steering"))
        assert resampled["stamp_jitter_s"] > 1e-3
        grid = imported.t + resampled["start_s"]  # s after the bag's first logged message
        truth = np.column_stack([np.interp(grid + stamps["start"], run.t, run.states[:, k]) for k in range(6)])
        assert truth[-1, 2] > 3 * math.pi  # the bags' yaw wrapped; the imported theta must not
        np.testing.assert_allclose(imported.states[:, :3], truth[:, :3], atol=1e-3)  # x, y, theta (unwrapped)
        assert choices["theta"] == "unwrapped"  # the quaternion gives the wrapped yaw
        np.testing.assert_allclose(imported.states[:, 3], truth[:, 3], atol=2e-2)  # v: its slope changes every step
        np.testing.assert_allclose(imported.states[:, 4], truth[:, 4], atol=2e-2)  # omega: measured, not derived
        np.testing.assert_allclose(imported.states[:, 5], truth[:, 5], atol=2e-3)  # delta: the bag's own type, deg
        assert "omega" not in choices and "delta" not in choices
        held = np.array([stamps["commands"][max(j for j, c in enumerate(stamps["drive"]) if c <= g)] for g in grid])
        np.testing.assert_array_equal(imported.inputs, held)


BAD = [
    ('topic = "/imu"\ncolumns = { x = "linear_acceleration.x" }', ["no topic '/imu'", "/drive, /odom, /steering"]),
    ('topic = "/odom"\ncolumns = { x = "pose.pose.positon.x" }', ["field 'x'", "'positon'", "nav_msgs/msg/Odometry"]),
    ('topic = "/odom"\ncolumns = { x = "child_frame_id" }', ["field 'x'", "child_frame_id is a string, not a number"]),
    ('topic = "/odom"\ncolumns = { theta = "yaw(pose.pose.position)" }', ["field 'theta'", "not a quaternion"]),
    ('topic = "/steering"\nstamp = "header"\ncolumns = { delta = "angle" }', ["no header.stamp"]),
]


@pytest.mark.parametrize(("entry", "needles"), BAD)
def test_bad_topics_and_fields_exit_2_naming_the_bag_and_field(bags, tmp_path: Path, entry: str, needles, capsys):
    root, _, _ = bags
    mapping = root / "bad.toml"
    mapping.write_text(f'[[files]]\nglob = "bags/run_a"\n{entry}\n')
    assert cli.main(["import", str(mapping), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert all(needle in err for needle in [str(root / "bags" / "run_a"), *needles]), err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    ("entry", "needle"),
    [
        ('topic = "/odom"\nstamp = "arrival"\ncolumns = { x = "pose.pose.position.x" }', "'stamp' must be one of"),
        ('topic = "/odom"\nheader = false\ncolumns = ["x"]', "'header' and 'delimiter' are for tables"),
        ('topic = "/odom"\ncolumns = { t = "header.stamp.sec" }', "time is its stamp"),
        ('topic = ""\ncolumns = { x = "a" }', "'topic' must be a non-empty string"),
    ],
)
def test_bad_topic_entries_are_config_errors(tmp_path: Path, entry: str, needle: str, capsys) -> None:
    mapping = tmp_path / "mapping.toml"
    mapping.write_text(f'[[files]]\nglob = "bags/*"\n{entry}\n')
    assert cli.main(["import", str(mapping), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert needle in err and "files[0]" in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "out").exists()


def test_an_unreadable_bag_exits_2_naming_it(tmp_path: Path, capsys) -> None:
    (tmp_path / "bags" / "broken").mkdir(parents=True)
    (tmp_path / "bags" / "broken" / "metadata.yaml").write_text("rosbag2_bagfile_information: {version: 5}\n")
    (tmp_path / "bags" / "truncated.mcap").write_bytes(b"\x89MCAP0\r\n")
    mapping = tmp_path / "mapping.toml"
    for bag in ("broken", "truncated.mcap"):
        mapping.write_text(
            f'[[files]]\nglob = "bags/{bag}"\ntopic = "/odom"\ncolumns = {{ x = "pose.pose.position.x" }}\n'
        )
        assert cli.main(["import", str(mapping), "--out", str(tmp_path / "out")]) == 2
        err = capsys.readouterr().err
        assert f"{tmp_path / 'bags' / bag}: cannot read it as a ROS 2 bag" in err and len(err.splitlines()) == 1, err
        assert not (tmp_path / "out").exists()
