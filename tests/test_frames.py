"""The planar <-> ROS 3D mapping (SPEC.md section 6), tested both ways."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_node import frames


def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate v by the unit quaternion q = (x, y, z, w) (Hamilton convention, as ROS uses)."""
    u, w = q[:3], q[3]
    return 2 * np.dot(u, v) * u + (w * w - np.dot(u, u)) * v + 2 * w * np.cross(u, v)


@pytest.mark.parametrize("theta", np.linspace(-math.pi + 1e-9, math.pi, 25))
def test_theta_quaternion_round_trip(theta):
    q = frames.theta_to_quaternion(theta)
    assert np.linalg.norm(q) == pytest.approx(1.0)
    assert frames.quaternion_to_theta(q) == pytest.approx(theta, abs=1e-12)
    assert frames.quaternion_to_theta(-q) == pytest.approx(theta, abs=1e-9)  # q and -q: the same rotation


def test_known_90_degree_case():
    q = frames.theta_to_quaternion(math.pi / 2)
    s = math.sqrt(0.5)
    np.testing.assert_allclose(q, [0.0, -s, 0.0, s], atol=1e-15)
    # Tilted 90 deg counter-clockwise, the body's x axis points straight up (world +z).
    np.testing.assert_allclose(_rotate(q, np.array([1.0, 0, 0])), [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(frames.rotation_matrix(math.pi / 2) @ [1.0, 0, 0], [0, 0, 1], atol=1e-12)


def test_counter_clockwise_is_positive():
    """Seen with x to the right and z up, a positive theta turns the body's x axis towards +z."""
    for theta in (0.1, 0.7, 2.0):
        bx = _rotate(frames.theta_to_quaternion(theta), np.array([1.0, 0, 0]))
        np.testing.assert_allclose(bx, [math.cos(theta), 0, math.sin(theta)], atol=1e-12)
        # The 2D cross product x_hat x bx > 0 is counter-clockwise in the (x, z) plane.
        assert 1.0 * bx[2] - 0.0 * bx[0] > 0
        np.testing.assert_allclose(frames.rotation_matrix(theta) @ [1.0, 0, 0], bx, atol=1e-12)


def test_quaternion_is_normalised_and_validated():
    q = 3.0 * frames.theta_to_quaternion(0.4)
    assert frames.quaternion_to_theta(q) == pytest.approx(0.4)
    with pytest.raises(ValueError, match="not a rotation about the y axis"):
        frames.quaternion_to_theta([0.0, 0.0, math.sin(0.2), math.cos(0.2)])  # a yaw
    with pytest.raises(ValueError, match="zero norm"):
        frames.quaternion_to_theta([0, 0, 0, 0])
    with pytest.raises(ValueError, match="finite"):
        frames.quaternion_to_theta([0, float("nan"), 0, 1])
    with pytest.raises(ValueError, match="4"):
        frames.quaternion_to_theta([0, 1, 0])


def test_positions_and_velocities_both_ways():
    np.testing.assert_array_equal(frames.planar_to_position(1.5, -2.0), [1.5, 0.0, -2.0])
    assert frames.position_to_planar([1.5, 0.0, -2.0]) == (1.5, -2.0)
    with pytest.raises(ValueError, match="off the vehicle's plane"):
        frames.position_to_planar([1.0, 0.5, 0.0])
    np.testing.assert_array_equal(frames.planar_to_linear_velocity(0.3, 0.4), [0.3, 0.0, 0.4])
    assert frames.linear_velocity_to_planar([0.3, 0.0, 0.4]) == (0.3, 0.4)
    for theta in (-2.5, -0.3, 0.0, 1.1):
        vb = frames.world_to_body_velocity(theta, 0.3, -0.8)
        np.testing.assert_allclose(vb, frames.rotation_matrix(theta).T @ [0.3, 0.0, -0.8], atol=1e-12)
        assert frames.body_to_world_velocity(theta, vb) == pytest.approx((0.3, -0.8))


def test_angular_velocity_matches_the_quaternion_rate():
    """omega -> (0, -omega, 0) is the angular velocity of the quaternion path theta(t) = omega t."""
    omega, h = 0.8, 1e-6
    q0, q1 = frames.theta_to_quaternion(0.3), frames.theta_to_quaternion(0.3 + omega * h)
    dq = (q1 - q0) / h
    # w_world = 2 dq q^*  (vector part), with q^* the conjugate.
    conj = np.array([-q0[0], -q0[1], -q0[2], q0[3]])
    x1, y1, z1, w1 = dq
    x2, y2, z2, w2 = conj
    prod = np.array([
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ])
    np.testing.assert_allclose(2 * prod, frames.angular_velocity_to_3d(omega), atol=1e-5)
    assert frames.angular_velocity_to_planar([0.0, -omega, 0.0]) == pytest.approx(omega)
    with pytest.raises(ValueError, match="not about the y axis"):
        frames.angular_velocity_to_planar([0.1, 0.0, 0.0])


@pytest.mark.parametrize("tail", [False, True])
def test_urdf_chain_puts_the_frames_where_odom_and_the_sim_put_them(tail: bool) -> None:
    """robot_state_publisher on the sim's JointState (names = joints) gives world -> base_link as
    odom does (SPEC section 6) and tail_link at the pivot, the tail's centre d' below it along the tail."""
    import xml.etree.ElementTree as ET

    from sim_node.params import VehicleParams
    from sim_node.urdf import urdf

    vehicle = VehicleParams.for_tail(tail)
    root = ET.fromstring(urdf(vehicle))
    joints = {j.get("name"): j for j in root.findall("joint")}
    assert tuple(joints) == vehicle.coordinate_names  # the JointState names, in order
    links = {link.get("name") for link in root.findall("link")}
    assert {"world", "base_link"} <= links and ("tail_link" in links) == tail
    state = {"p_x": 1.5, "p_y": -0.7, "theta": 0.4, "phi": -0.9}
    # compose the chain from world: translations along prismatic axes, rotations about revolute axes
    pos, rot, frame_of = np.zeros(3), np.eye(3), {}
    for name, joint in joints.items():
        origin = joint.find("origin")
        assert origin.get("xyz") == "0 0 0" and origin.get("rpy") == "0 0 0", name  # what the composition assumes
        axis = np.array([float(v) for v in joint.find("axis").get("xyz").split()])
        if joint.get("type") == "prismatic":
            pos = pos + rot @ axis * state[name]
        else:
            k = axis / np.linalg.norm(axis)
            K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
            rot = rot @ (np.eye(3) + math.sin(state[name]) * K + (1 - math.cos(state[name])) * K @ K)
        frame_of[joint.find("child").get("link")] = (pos.copy(), rot.copy())
    p, r = frame_of["base_link"]
    np.testing.assert_allclose(p, frames.planar_to_position(1.5, -0.7), atol=1e-12)
    np.testing.assert_allclose(r, frames.rotation_matrix(0.4), atol=1e-12)
    if tail:  # the tail's centre: (p_x + d' sin psi, p_y - d' cos psi), psi = theta + phi (sim_node.world)
        p, r = frame_of["tail_link"]
        psi, dt = 0.4 - 0.9, vehicle.tail_com
        np.testing.assert_allclose(p + r @ np.array([0.0, 0.0, -dt]),
                                   frames.planar_to_position(1.5 + dt * math.sin(psi), -0.7 - dt * math.cos(psi)),
                                   atol=1e-12)
