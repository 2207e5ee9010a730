"""ROS 2 bag input (and output, for tests and examples) through ``rosbags`` (pure Python, no
ROS install; the ``identify`` extra).

The joint topic holds ``sensor_msgs/msg/JointState`` (position, velocity; stamped by the
header); the torque topic ``std_msgs/msg/Float64MultiArray`` (franka_ros2's and ros2_control's
effort commands) or ``JointState`` (its effort), in the robot's joint order or named. Each
joint sample gets the last torque command received at or before its stamp (bag time).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from nsi_jax.errors import LogError

from .log import RobotLog, check

JOINT_STATE = "sensor_msgs/msg/JointState"
FLOAT_ARRAY = "std_msgs/msg/Float64MultiArray"


def _rosbags():
    try:
        from rosbags.rosbag2 import Reader, Writer
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise LogError(
            "reading a ROS 2 bag needs the rosbags package: pip install 'nsi_jax[identify]'"
        ) from None
    return Reader, Writer, get_typestore(Stores.ROS2_HUMBLE)


def _names(robot, names: Sequence[str] | None) -> list[str]:
    if names is not None:
        if len(names) != robot.n:
            raise LogError(
                f"--joint-names: {len(names)} names for a {robot.n}-joint robot; name the arm "
                f"joints in the order of `nsi-jax robot inspect`"
            )
        return list(names)
    return list(robot.ros_joint_names or robot.joint_names)


def _order(msg_names: list[str], want: list[str], topic: str) -> np.ndarray:
    missing = [n for n in want if n not in msg_names]
    if missing:
        raise LogError(
            f"{topic}: joint(s) {missing[:3]} not in the message's names {msg_names[:8]}; "
            f"pass --joint-names in the robot's order"
        )
    return np.array([msg_names.index(n) for n in want])


def read_bag(
    path: str | Path,
    robot,
    joint_topic: str = "/joint_states",
    torque_topic: str = "/effort_controller/commands",
    joint_names: Sequence[str] | None = None,
    gravity: str = "added-by-robot",
) -> RobotLog:
    """A checked :class:`~nsi_jax.identify.log.RobotLog` from the bag folder ``path``."""
    Reader, _, store = _rosbags()
    want = _names(robot, joint_names)
    t, q, dq, tau_t, tau = [], [], [], [], []
    try:
        reader = Reader(Path(path))
    except Exception as e:  # rosbags raises its own error types for unreadable bags
        raise LogError(f"{path}: not a readable ROS 2 bag: {e}") from e
    with reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        for topic, kinds in (
            (joint_topic, (JOINT_STATE,)),
            (torque_topic, (JOINT_STATE, FLOAT_ARRAY)),
        ):
            if topic not in topics:
                opt = "--joint-topic" if topic == joint_topic else "--torque-topic"
                raise LogError(f"{path}: no topic {topic!r} (topics: {sorted(topics)}); pass {opt}")
            if topics[topic] not in kinds:
                raise LogError(
                    f"{path}: topic {topic!r} is {topics[topic]}, expected one of {list(kinds)}"
                )
        conns = [c for c in reader.connections if c.topic in (joint_topic, torque_topic)]
        order = None
        for conn, stamp, raw in reader.messages(connections=conns):
            msg = store.deserialize_cdr(raw, conn.msgtype)
            if conn.topic == joint_topic:
                order = _order(list(msg.name), want, joint_topic) if order is None else order
                t.append(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
                q.append(np.asarray(msg.position)[order])
                dq.append(
                    np.asarray(msg.velocity)[order]
                    if len(msg.velocity)
                    else np.full(robot.n, np.nan)
                )
            else:
                if conn.msgtype == FLOAT_ARRAY:
                    v = np.asarray(msg.data)
                else:
                    v = np.asarray(msg.effort)[_order(list(msg.name), want, torque_topic)]
                tau_t.append(stamp)
                tau.append(v)
    if not t or not tau:
        topic = joint_topic if not t else torque_topic
        raise LogError(f"{path}: topic {topic!r} has no messages; record it")
    bad = [len(v) for v in tau if len(v) != robot.n]
    if bad:
        raise LogError(
            f"{torque_topic}: {bad[0]} torques in a command for a {robot.n}-joint robot; "
            f"command the arm joints only"
        )
    # the command in force at each joint sample: the last received at or before its stamp [ns]
    t_ns = np.array(t, np.int64)
    idx = np.searchsorted(np.array(tau_t, np.int64), t_ns, side="right") - 1
    log = RobotLog(
        t_s=(t_ns - t_ns[0]) * 1e-9,
        q_rad=np.array(q),
        qdot_rad_s=np.array(dq),
        tau_Nm=np.array(tau)[np.clip(idx, 0, len(tau) - 1)],
        gravity=gravity,
    )
    return check(log, robot.n, where=f"{path} ({joint_topic})")


def write_bag(
    log: RobotLog,
    path: str | Path,
    joint_names: Sequence[str],
    joint_topic: str = "/joint_states",
    torque_topic: str = "/effort_controller/commands",
    t0_ns: int = 1_700_000_000 * 10**9,
) -> Path:
    """Write ``log`` as a ROS 2 bag folder ``path`` (must not exist): JointState on
    ``joint_topic`` and Float64MultiArray on ``torque_topic``, both at each sample's time."""
    _, Writer, store = _rosbags()
    p = Path(path)
    if p.exists():
        raise LogError(f"{p}: exists; choose a new bag folder")
    types = store.types
    JointState, Header, Time = (
        types[JOINT_STATE],
        types["std_msgs/msg/Header"],
        types["builtin_interfaces/msg/Time"],
    )
    Array, Layout = types[FLOAT_ARRAY], types["std_msgs/msg/MultiArrayLayout"]
    with Writer(p, version=8) as w:
        cj = w.add_connection(joint_topic, JOINT_STATE, typestore=store)
        ct = w.add_connection(torque_topic, FLOAT_ARRAY, typestore=store)
        for k in range(len(log)):
            ns = t0_ns + round(float(log.t_s[k]) * 1e9)
            stamp = Time(sec=ns // 10**9, nanosec=ns % 10**9)
            msg = JointState(
                header=Header(stamp=stamp, frame_id=""),
                name=list(joint_names),
                position=np.asarray(log.q_rad[k], np.float64),
                velocity=np.asarray(log.qdot_rad_s[k], np.float64),
                effort=np.zeros(0),
            )
            w.write(cj, ns, store.serialize_cdr(msg, JOINT_STATE))
            cmd = Array(
                layout=Layout(dim=[], data_offset=0), data=np.asarray(log.tau_Nm[k], np.float64)
            )
            w.write(ct, ns, store.serialize_cdr(cmd, FLOAT_ARRAY))
    return p
