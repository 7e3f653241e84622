"""The one mapping between the thesis's planar coordinates and ROS's 3D frames (SPEC.md section 6).

The thesis works in a vertical plane: ``p_x`` to the right, ``p_y`` up, ``theta`` the body's
angle from +x, counter-clockwise positive (thesis 3.5). ROS (REP 103) is x east / forward,
y left, z up. We put the thesis's plane in the world x-z plane:

* position ``(p_x, p_y)`` -> ``(x, y, z) = (p_x, 0, p_y)``;
* ``theta`` is a rotation about **-y**: seen with x to the right and z up (looking along
  +y), a rotation about +y turns x towards -z, i.e. clockwise; so the thesis's
  counter-clockwise-positive angle is a rotation about -y, quaternion
  ``(x, y, z, w) = (0, -sin(theta/2), 0, cos(theta/2))``;
* angular velocity ``omega`` -> ``(0, -omega, 0)`` (the same in world and body frames, since
  the rotation axis is the y axis of both).

``nav_msgs/Odometry`` expresses its twist in the child frame (``base_link``), so linear
velocities are also offered rotated into the body frame.

No ROS imports: this module is used by the message builders, the reader and the tests alike.
"""

from __future__ import annotations

import math

import numpy as np

# A quaternion whose x and z parts exceed this (after normalisation) is not a rotation about y.
_AXIS_TOLERANCE = 1e-6


def theta_to_quaternion(theta: float) -> np.ndarray:
    """Body angle (rad, CCW positive in the x-z plane) -> quaternion ``(x, y, z, w)``."""
    half = 0.5 * float(theta)
    return np.array([0.0, -math.sin(half), 0.0, math.cos(half)])


def quaternion_to_theta(q: object) -> float:
    """Quaternion ``(x, y, z, w)`` -> body angle in (-pi, pi].

    The quaternion is normalised first (recorded or hand-written ones rarely have unit norm
    exactly). Raises ``ValueError`` if it is not four finite numbers, has zero norm, or is not
    a rotation about the y axis (the vehicle cannot roll or yaw out of its plane).
    """
    try:
        arr = np.asarray(q, dtype=float).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"quaternion must be 4 numbers (x, y, z, w), got {q!r}") from exc
    if arr.shape != (4,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"quaternion must be 4 finite numbers (x, y, z, w), got {arr.tolist()}")
    norm = float(np.linalg.norm(arr))
    if norm < 1e-12:
        raise ValueError("quaternion has zero norm")
    x, y, z, w = arr / norm
    if abs(x) > _AXIS_TOLERANCE or abs(z) > _AXIS_TOLERANCE:
        raise ValueError(
            f"quaternion {arr.tolist()} is not a rotation about the y axis (x={x:.3g}, z={z:.3g} after normalising); "
            "the planar vehicle can only pitch in the x-z plane"
        )
    theta = 2.0 * math.atan2(-y, w)
    # q and -q are the same rotation: wrap into (-pi, pi].
    if theta > math.pi:
        theta -= 2.0 * math.pi
    elif theta <= -math.pi:
        theta += 2.0 * math.pi
    return theta


def planar_to_position(p_x: float, p_y: float) -> np.ndarray:
    """Planar position -> world ``(x, y, z) = (p_x, 0, p_y)``."""
    return np.array([float(p_x), 0.0, float(p_y)])


def position_to_planar(xyz: object, tolerance: float = 1e-6) -> tuple[float, float]:
    """World ``(x, y, z)`` -> planar ``(p_x, p_y)``; ``ValueError`` if the point is off the plane."""
    arr = np.asarray(xyz, dtype=float).reshape(-1)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"position must be 3 finite numbers (x, y, z), got {arr.tolist()}")
    if abs(arr[1]) > tolerance:
        raise ValueError(f"position {arr.tolist()} is off the vehicle's plane y = 0")
    return float(arr[0]), float(arr[2])


def planar_to_linear_velocity(v_x: float, v_y: float) -> np.ndarray:
    """Planar velocity -> world-frame ``(v_x, 0, v_y)``."""
    return np.array([float(v_x), 0.0, float(v_y)])


def linear_velocity_to_planar(v: object) -> tuple[float, float]:
    """World-frame linear velocity ``(x, y, z)`` -> planar ``(v_x, v_y)``."""
    arr = np.asarray(v, dtype=float).reshape(-1)
    if arr.shape != (3,):
        raise ValueError(f"velocity must be 3 numbers (x, y, z), got {arr.tolist()}")
    return float(arr[0]), float(arr[2])


def world_to_body_velocity(theta: float, v_x: float, v_y: float) -> np.ndarray:
    """Planar world velocity -> the same vector in the body frame ``base_link`` (3D).

    The body's rotation matrix is R = R_y(-theta); body coordinates are R^T v.
    """
    c, s = math.cos(theta), math.sin(theta)
    return np.array([c * v_x + s * v_y, 0.0, -s * v_x + c * v_y])


def body_to_world_velocity(theta: float, v_body: object) -> tuple[float, float]:
    """Body-frame 3D linear velocity -> planar world velocity ``(v_x, v_y)`` (inverse of the above)."""
    arr = np.asarray(v_body, dtype=float).reshape(-1)
    if arr.shape != (3,):
        raise ValueError(f"velocity must be 3 numbers (x, y, z), got {arr.tolist()}")
    c, s = math.cos(theta), math.sin(theta)
    return float(c * arr[0] - s * arr[2]), float(s * arr[0] + c * arr[2])


def angular_velocity_to_3d(omega: float) -> np.ndarray:
    """Planar angular rate (CCW positive) -> 3D angular velocity ``(0, -omega, 0)``."""
    return np.array([0.0, -float(omega), 0.0])


def angular_velocity_to_planar(w: object, tolerance: float = 1e-6) -> float:
    """3D angular velocity -> planar rate; ``ValueError`` if it has an out-of-plane part."""
    arr = np.asarray(w, dtype=float).reshape(-1)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"angular velocity must be 3 finite numbers, got {arr.tolist()}")
    if abs(arr[0]) > tolerance or abs(arr[2]) > tolerance:
        raise ValueError(f"angular velocity {arr.tolist()} is not about the y axis")
    return -float(arr[1])


def rotation_matrix(theta: float) -> np.ndarray:
    """3x3 rotation of the body frame in the world frame (columns: body axes in world coordinates)."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])
