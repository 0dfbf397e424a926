"""ROS bags into the importer's signals: one topic of one bag as ``{signal: array}`` in canonical units.

A bag is a rosbag2 directory (``metadata.yaml`` beside .db3 or .mcap storage), a single .mcap file or a ROS 1
``.bag`` file. A mapping entry names the topic and, per signal, a dotted attribute path into the deserialized message
(``pose.pose.position.x``) or ``yaw(Q)`` of a quaternion field ``Q``: atan2(2(wz + xy), 1 - 2(y² + z²)). The time
"t" is the message's ``header.stamp`` (``stamp = "header"``, the default where the message has one) or the time the
bag logged it (``stamp = "receive"``), in seconds after the bag's first logged message: one origin for all topics of
a bag, and small numbers (seconds since the epoch in float64 resolve only 0.2 µs, too coarse for a fixed grid).
ROS 2 messages are deserialized with the types of ROS 2 Humble, ``ackermann_msgs`` (``ACKERMANN_MSGS``) and, for a
type neither holds, the definition the bag carries; ROS 1 messages with the definitions a ROS 1 bag always carries
(its types named the ROS 2 way, ``nav_msgs/msg/Odometry``, as rosbags reads them).
"""

from __future__ import annotations

import math
import operator
import re
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np
from rosbags.interfaces import Connection, MessageDefinitionFormat, Nodetype
from rosbags.rosbag1 import Reader as Reader1
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from testbed.errors import DataError, first_line

STAMPS = ("header", "receive")
"""Where a topic's time comes from: the messages' ``header.stamp`` or the time the bag logged them."""
ACKERMANN_MSGS = {
    "ackermann_msgs/msg/AckermannDrive": (
        "float32 steering_angle\nfloat32 steering_angle_velocity\nfloat32 speed\nfloat32 acceleration\nfloat32 jerk\n"
    ),
    "ackermann_msgs/msg/AckermannDriveStamped": "std_msgs/Header header\nAckermannDrive drive\n",
}
"""The .msg definitions of the ackermann_msgs types (not in ROS 2 Humble's typestore), by type name."""
NUMERIC = {
    "bool", "byte", "char", "octet", "int8", "uint8", "int16", "uint16",
    "int32", "uint32", "int64", "uint64", "float32", "float64",
}  # fmt: skip
"""The primitive field types read as numbers."""
_YAW = re.compile(r"yaw\((.+)\)")


BAG_SUFFIXES = (".mcap", ".bag")
"""The suffixes of single-file bags: MCAP (ROS 2) and ROS 1."""


def is_bag(path: Path) -> bool:
    """Whether ``path`` is a bag: a directory holding ``metadata.yaml``, a ``.mcap`` or a ROS 1 ``.bag`` file."""
    return (path.is_dir() and (path / "metadata.yaml").is_file()) or (path.is_file() and path.suffix in BAG_SUFFIXES)


def bag_kind(path: Path) -> str:
    """What kind of bag ``path`` is read as, for messages: ``"ROS 1 bag"`` or ``"ROS 2 bag"``."""
    return "ROS 1 bag" if path.suffix == ".bag" and not path.is_dir() else "ROS 2 bag"


def read_topic(
    path: Path,
    topic: str,
    columns: Mapping[str, str],
    *,
    stamp: str | None = None,
    scale: Mapping[str, float] | None = None,
) -> dict[str, np.ndarray]:
    """The signals of one topic of a bag: "t" (s after the bag's start, the stamp ``stamp`` names) and one per column.

    Args:
        path: the bag (a rosbag2 directory, a .mcap file or a ROS 1 .bag file).
        topic: the topic, e.g. ``"/odom"``.
        columns: signal -> field path (``"twist.twist.linear.x"``) or ``"yaw(pose.pose.orientation)"``.
        stamp: ``"header"``, ``"receive"`` or None (the header stamp where the message type has one).
        scale: signal -> factor to its canonical unit (1 where missing).

    Returns:
        signal -> values, shape ``(n_messages,)``, float, in the bag's order of messages.

    Raises:
        DataError: the bag cannot be read, has no such topic (the message lists the ones it has) or no messages on
            it, a field path is not in the message type, a field is not a number, or a value is not finite.
    """
    ros1 = bag_kind(path) == "ROS 1 bag"
    try:
        with Reader1(path) if ros1 else Reader(path) as reader:
            connections = [c for c in reader.connections if c.topic == topic]
            if not connections:
                topics = ", ".join(sorted(reader.topics)) or "none"
                raise DataError(f"{path}: no topic {topic!r} in the bag (topics: {topics})")
            msgtypes = sorted({c.msgtype for c in connections})
            if len(msgtypes) > 1:
                raise DataError(f"{path}: topic {topic!r} carries several message types ({', '.join(msgtypes)})")
            msgtype = msgtypes[0]
            typestore = _ros1_typestore(connections) if ros1 else _typestore(path, connections)
            deserialize = typestore.deserialize_ros1 if ros1 else typestore.deserialize_cdr
            where = f"{path}: topic {topic!r} ({msgtype})"
            has_header = _leaf(typestore, msgtype, "header.stamp") == (Nodetype.NAME, "builtin_interfaces/msg/Time")
            if stamp == "header" and not has_header:
                raise DataError(f'{where}: stamp = "header" but the message has no header.stamp; use "receive"')
            from_header = has_header and stamp != "receive"
            getters = [
                _getter(typestore, msgtype, spec, f"{where}: field {signal!r}") for signal, spec in columns.items()
            ]
            stamps, rows = [], []
            for connection, logged_ns, raw in reader.messages(connections=connections):
                message = deserialize(raw, connection.msgtype)
                if from_header:
                    stamps.append(message.header.stamp.sec * 1_000_000_000 + message.header.stamp.nanosec)
                else:
                    stamps.append(logged_ns)
                rows.append([get(message) for get in getters])
            origin = reader.start_time  # ns since the epoch of the bag's first logged message
    except DataError:
        raise
    except Exception as error:  # corrupt storage makes rosbags raise anything from KeyError to SyntaxError
        kind = type(error).__name__
        raise DataError(f"{path}: cannot read it as a {bag_kind(path)} ({kind}: {first_line(error)})") from error
    if not rows:
        raise DataError(f"{where}: no messages on the topic")
    values = np.asarray(rows, dtype=float).reshape(len(rows), len(getters))
    out = {"t": (np.asarray(stamps, dtype=np.int64) - origin) / 1e9}
    for k, (signal, spec) in enumerate(columns.items()):
        bad = ~np.isfinite(values[:, k])
        if bad.any():
            row = int(np.argmax(bad))
            raise DataError(f"{where}: field {signal!r} ({spec}): non-finite value {values[row, k]} at message {row}")
        out[signal] = values[:, k] * (scale or {}).get(signal, 1.0)
    return out


def _typestore(path: Path, connections: list[Connection]) -> Typestore:
    """ROS 2 Humble's types, ackermann_msgs and the bag's definitions of the connections' types neither holds."""
    typestore = get_typestore(Stores.ROS2_HUMBLE)
    types = {}
    for name, text in ACKERMANN_MSGS.items():
        types.update(get_types_from_msg(text, name))
    typestore.register(types)
    for connection in connections:
        if connection.msgtype in typestore.types:
            continue
        definition = connection.msgdef
        if definition.format == MessageDefinitionFormat.MSG:
            types = get_types_from_msg(definition.data, connection.msgtype)
        elif definition.format == MessageDefinitionFormat.IDL:
            sep = "=" * 80 + "\n"  # several IDL files, each after a separator and an "IDL: <name>" line
            bundled = definition.data.startswith(f"{sep}IDL: ")
            texts = [d.split("\n", 1)[1] for d in definition.data.split(sep)[1:]] if bundled else [definition.data]
            types = {name: tree for text in texts for name, tree in get_types_from_idl(text).items()}
        else:
            raise DataError(
                f"{path}: topic {connection.topic!r}: message type {connection.msgtype} is not a ROS 2 Humble or "
                "ackermann_msgs type and the bag carries no definition of it"
            )
        typestore.register({name: tree for name, tree in types.items() if name not in typestore.types})
    return typestore


def _ros1_typestore(connections: list[Connection]) -> Typestore:
    """The types of a ROS 1 bag's connections, from the definitions it carries (ROS 1 types differ from ROS 2's:
    its ``std_msgs/Header`` has a ``seq``)."""
    typestore = get_typestore(Stores.EMPTY)
    for connection in connections:
        types = get_types_from_msg(connection.msgdef.data, connection.msgtype)
        typestore.register({name: tree for name, tree in types.items() if name not in typestore.types})
    return typestore


def _leaf(typestore: Typestore, msgtype: str, field: str) -> tuple[Nodetype, object] | str:
    """The (node type, details) of a dotted field path in ``msgtype``, or why it is not there."""
    node: tuple[Nodetype, object] = (Nodetype.NAME, msgtype)
    for depth, name in enumerate(field.split(".")):
        if node[0] != Nodetype.NAME:
            return f"{'.'.join(field.split('.')[:depth])} is not a message"
        owner = str(node[1])
        fields = dict(typestore.fielddefs[owner][1])
        if name not in fields:
            return f"{owner} has no field {name!r} (its fields: {', '.join(fields)})"
        node = fields[name]
    return node


def _getter(typestore: Typestore, msgtype: str, spec: str, where: str) -> Callable[[object], float]:
    """The function of a message that gives the number ``spec`` names (a field path or ``yaw(Q)``), checked."""
    quaternion = _YAW.fullmatch(spec.strip())
    field = quaternion.group(1).strip() if quaternion else spec.strip()
    node = _leaf(typestore, msgtype, field)
    if isinstance(node, str):
        raise DataError(f"{where}: no field {field!r} in {msgtype}: {node}")
    if quaternion:
        parts = dict(typestore.fielddefs[str(node[1])][1]) if node[0] == Nodetype.NAME else {}
        if not all(k in parts and parts[k][0] == Nodetype.BASE and parts[k][1][0] in NUMERIC for k in "xyzw"):
            raise DataError(f"{where}: yaw({field}): {field} is not a quaternion (numeric x, y, z, w)")
        get = operator.attrgetter(field)
        return lambda message: _yaw(get(message))
    if node[0] != Nodetype.BASE or node[1][0] not in NUMERIC:
        kind = f"a message ({node[1]})" if node[0] == Nodetype.NAME else "an array or sequence"
        kind = f"a {node[1][0]}" if node[0] == Nodetype.BASE else kind
        raise DataError(f"{where}: {field} is {kind}, not a number; name a numeric field of {msgtype}")
    return operator.attrgetter(field)


def _yaw(q: object) -> float:
    """The yaw (rad) of a quaternion message (x, y, z, w): the rotation about z of the ZYX Euler angles."""
    x, y, z, w = q.x, q.y, q.z, q.w
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
