"""ROS 2 messages of the bi-rotor graph: the topic table, builders from numpy, validating parsers.

This module imports the message packages only (never ``rclpy``): the simulator node, the
controller nodes, the in-process rollout writer and the tests build and parse messages here,
so all of them agree on layouts and units (SI, REP 103; the planar <-> 3D mapping lives in
:mod:`sim_node.frames`).

Topic table (INTERFACES.md), names relative to the node namespace (default ``birotor``),
plus the global ``/clock``:

=========================  ===========================  =====================================
topic                      type                         content
=========================  ===========================  =====================================
``/clock``                 rosgraph_msgs/msg/Clock      sim time, once per step
``state``                  sensor_msgs/msg/JointState   q, q_dot and the generalized forces
``rotor_thrust``           std_msgs/msg/Float64MultiArray  actual ``[f_l, f_r]`` N
``odom``                   nav_msgs/msg/Odometry        ``world`` -> ``base_link``
``cmd/thrust``             std_msgs/msg/Float64MultiArray  commanded ``[f_l, f_r]`` N
``cmd/tail_torque``        std_msgs/msg/Float64         commanded tail torque N m (tail only)
=========================  ===========================  =====================================

Known trap (FastCDR): a serialized message is padded to a multiple of 8 bytes with
uninitialized bytes, and ``rosbags`` rejects a message that ends in more than 3 such bytes.
A JointState whose last array (``effort``) is empty ends that way, so :func:`state_msg`
always fills ``effort`` (with the generalized forces of Eq. 4.12).
"""

from __future__ import annotations

import math
from array import array
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from nav_msgs.msg import Odometry
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray

from sim_node import frames
from sim_node.params import VehicleParams

NAMESPACE = "birotor"
WORLD_FRAME = "world"
BODY_FRAME = "base_link"
TAIL_FRAME = "tail_link"

# Relative name -> type; "/clock" is global.
RELATIVE_TOPICS: dict[str, str] = {
    "state": "sensor_msgs/msg/JointState",
    "rotor_thrust": "std_msgs/msg/Float64MultiArray",
    "odom": "nav_msgs/msg/Odometry",
    "cmd/thrust": "std_msgs/msg/Float64MultiArray",
    "cmd/tail_torque": "std_msgs/msg/Float64",
}
CLOCK_TOPIC = "/clock"
CLOCK_TYPE = "rosgraph_msgs/msg/Clock"

# The full table for the default namespace.
TOPICS: dict[str, str] = {CLOCK_TOPIC: CLOCK_TYPE} | {f"/{NAMESPACE}/{k}": v for k, v in RELATIVE_TOPICS.items()}

# Generalized forces of Eq. 4.12, in the order of VehicleParams.coordinate_names.
EFFORT_NAMES_NO_TAIL: tuple[str, ...] = ("f_x", "f_y", "tau")
EFFORT_NAMES_TAIL: tuple[str, ...] = ("f_x", "f_y", "tau", "tau_tail")


def topic_name(relative: str, namespace: str = NAMESPACE) -> str:
    """Full name of a topic of the table (``"state"`` -> ``"/birotor/state"``; ``"/clock"`` stays)."""
    if relative in (CLOCK_TOPIC, "clock"):
        return CLOCK_TOPIC
    if relative not in RELATIVE_TOPICS:
        raise ValueError(f"unknown topic {relative!r}; known: {sorted(RELATIVE_TOPICS)} and /clock")
    ns = namespace.strip("/")
    return f"/{ns}/{relative}" if ns else f"/{relative}"


def topics_for(vehicle: VehicleParams, namespace: str = NAMESPACE) -> dict[str, str]:
    """Full name -> type of the topics a run of this vehicle has (no tail-torque topic without tail)."""
    out = {CLOCK_TOPIC: CLOCK_TYPE}
    for rel, typ in RELATIVE_TOPICS.items():
        if rel == "cmd/tail_torque" and not vehicle.tail:
            continue
        out[topic_name(rel, namespace)] = typ
    return out


# --- helpers ---------------------------------------------------------------------------
def time_msg(t_ns: int) -> Time:
    """Non-negative integer nanoseconds -> builtin_interfaces/Time."""
    t_ns = int(t_ns)
    if t_ns < 0:
        raise ValueError(f"time must be >= 0 ns, got {t_ns}")
    return Time(sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000)


def time_to_ns(stamp: Any) -> int:
    """builtin_interfaces/Time (or anything with ``sec`` / ``nanosec``) -> integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _floats(values: object, what: str, length: int | None = None) -> array:
    arr = np.asarray(values, dtype=float).reshape(-1)
    if length is not None and arr.shape != (length,):
        raise ValueError(f"{what} must have {length} values, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} has a non-finite value: {arr.tolist()}")
    # array('d') passes the generated setters' type check without a per-element Python loop.
    return array("d", arr.tobytes())


def _coordinate_indices(vehicle: VehicleParams) -> tuple[list[int], list[int]]:
    """Indices of q and q_dot in the SPEC state vector [p_x, p_y, theta, v_x, v_y, omega(, phi, phi_dot)]."""
    if vehicle.tail:
        return [0, 1, 2, 6], [3, 4, 5, 7]
    return [0, 1, 2], [3, 4, 5]


# --- builders --------------------------------------------------------------------------
def clock_msg(t_ns: int) -> Clock:
    return Clock(clock=time_msg(t_ns))


def state_msg(vehicle: VehicleParams, t_ns: int, state: np.ndarray, forces: np.ndarray) -> JointState:
    """JointState: name = coordinates, position = q, velocity = q_dot, effort = generalized forces (4.12)."""
    x = np.asarray(state, dtype=float)
    if x.shape != (vehicle.state_dim,):
        raise ValueError(f"state must have {vehicle.state_dim} values {vehicle.state_names}, got shape {x.shape}")
    qi, vi = _coordinate_indices(vehicle)
    n_q = len(qi)
    msg = JointState()
    msg.header.stamp = time_msg(t_ns)
    msg.header.frame_id = WORLD_FRAME
    msg.name = list(vehicle.coordinate_names)
    msg.position = _floats(x[qi], "state position")
    msg.velocity = _floats(x[vi], "state velocity")
    msg.effort = _floats(forces, "generalized forces", n_q)  # always filled: see the module note
    return msg


def rotor_thrust_msg(thrust: np.ndarray, stamp_ns: int | None = None) -> Float64MultiArray:
    """Actual rotor thrusts [f_l, f_r] in N.

    The message type has no header: with ``stamp_ns`` the step it belongs to is carried like
    the lockstep command tag (``layout.dim[0].label = "answers_ns=<stamp_ns>"``), so a recorder
    dates it by its content, not by when it arrived.
    """
    msg = Float64MultiArray(data=_floats(thrust, "rotor thrust [f_l, f_r]", 2))
    if stamp_ns is not None:
        from std_msgs.msg import MultiArrayDimension

        msg.layout.dim = [MultiArrayDimension(label=f"answers_ns={int(stamp_ns)}", size=2, stride=2)]
    return msg


def odom_msg(vehicle: VehicleParams, t_ns: int, state: np.ndarray) -> Odometry:
    """Odometry ``world`` -> ``base_link``; twist in the child frame (REP 105, nav_msgs convention)."""
    x = np.asarray(state, dtype=float)
    if x.shape != (vehicle.state_dim,) or not np.all(np.isfinite(x)):
        raise ValueError(f"state must be {vehicle.state_dim} finite values {vehicle.state_names}, got {x.tolist()}")
    px, py, theta, vx, vy, omega = (float(v) for v in x[:6])
    msg = Odometry()
    msg.header.stamp = time_msg(t_ns)
    msg.header.frame_id = WORLD_FRAME
    msg.child_frame_id = BODY_FRAME
    pos = frames.planar_to_position(px, py)
    q = frames.theta_to_quaternion(theta)
    p = msg.pose.pose
    p.position.x, p.position.y, p.position.z = (float(v) for v in pos)
    p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w = (float(v) for v in q)
    lin = frames.world_to_body_velocity(theta, vx, vy)
    ang = frames.angular_velocity_to_3d(omega)
    t = msg.twist.twist
    t.linear.x, t.linear.y, t.linear.z = (float(v) for v in lin)
    t.angular.x, t.angular.y, t.angular.z = (float(v) for v in ang)
    return msg


def thrust_cmd_msg(cmd: np.ndarray) -> Float64MultiArray:
    """Commanded rotor thrusts [f_l, f_r] in N (the first two entries of an SI command)."""
    c = np.asarray(cmd, dtype=float).reshape(-1)
    if c.size not in (2, 3):
        raise ValueError(f"command must be [f_l, f_r] or [f_l, f_r, tau_tail], got {c.size} values")
    return Float64MultiArray(data=_floats(c[:2], "thrust command [f_l, f_r]", 2))


def tail_cmd_msg(tau: float) -> Float64:
    """Commanded tail joint torque in N m."""
    value = float(tau)
    if not math.isfinite(value):
        raise ValueError(f"tail torque must be finite, got {tau!r}")
    return Float64(data=value)


# --- parsers ---------------------------------------------------------------------------
def state_from_msg(vehicle: VehicleParams, msg: Any) -> np.ndarray:
    """JointState -> SPEC state vector, looking joints up by name (any order; extra joints ignored).

    Raises ``ValueError`` naming what is wrong: a missing coordinate, arrays whose length
    does not match ``name``, or a non-finite value.
    """
    names = list(msg.name)
    position = np.asarray(msg.position, dtype=float)
    velocity = np.asarray(msg.velocity, dtype=float)
    if len(position) != len(names) or len(velocity) != len(names):
        raise ValueError(
            f"JointState arrays do not match its {len(names)} names: "
            f"{len(position)} positions, {len(velocity)} velocities"
        )
    index = {n: i for i, n in enumerate(names)}
    missing = [n for n in vehicle.coordinate_names if n not in index]
    if missing:
        expected = list(vehicle.coordinate_names)
        raise ValueError(f"JointState lacks joint(s) {missing}; it has {names}, expected {expected}")
    qi, vi = _coordinate_indices(vehicle)
    out = np.zeros(vehicle.state_dim)
    for name, i_q, i_v in zip(vehicle.coordinate_names, qi, vi, strict=True):
        out[i_q] = position[index[name]]
        out[i_v] = velocity[index[name]]
    if not np.all(np.isfinite(out)):
        raise ValueError(f"JointState has a non-finite value: {out.tolist()}")
    return out


def effort_from_msg(vehicle: VehicleParams, msg: Any) -> np.ndarray:
    """JointState effort -> generalized forces in ``coordinate_names`` order (NaN if not recorded)."""
    names = list(msg.name)
    effort = np.asarray(msg.effort, dtype=float)
    if len(effort) == 0:
        return np.full(len(vehicle.coordinate_names), np.nan)
    if len(effort) != len(names):
        raise ValueError(f"JointState has {len(effort)} efforts for {len(names)} names")
    index = {n: i for i, n in enumerate(names)}
    return np.array([effort[index[n]] if n in index else np.nan for n in vehicle.coordinate_names])


def thrust_from_msg(msg: Any) -> np.ndarray:
    """Float64MultiArray [f_l, f_r] -> array of 2 finite values, else ``ValueError``."""
    data = np.asarray(msg.data, dtype=float).reshape(-1)
    if data.shape != (2,):
        raise ValueError(f"thrust message must hold 2 values [f_l, f_r], got {data.size}")
    if not np.all(np.isfinite(data)):
        raise ValueError(f"thrust message has a non-finite value: {data.tolist()}")
    return data


def tail_from_msg(msg: Any) -> float:
    """Float64 tail torque -> finite float, else ``ValueError``."""
    try:
        value = float(msg.data)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"tail torque message must hold one number, got {getattr(msg, 'data', msg)!r}") from exc
    if not math.isfinite(value):
        raise ValueError(f"tail torque is not finite: {value}")
    return value
