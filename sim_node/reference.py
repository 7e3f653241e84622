"""The analytic dynamics the pymunk world must converge to.

Without tail: Newton's equations 3.8-3.10. With tail: the Euler-Lagrange model
``M(q) q_ddot = rhs`` of 4.13/4.14, with SPEC's erratum applied to the second row of
4.13 (the printed row omits gravity; the potential 4.9 gives ``-(M + m) g``).

All functions are plain numpy and take *actual* rotor thrusts (after the motor lag).
"""

from __future__ import annotations

import numpy as np

from sim_node.params import VehicleParams


def generalized_forces(state: np.ndarray, thrust: np.ndarray, tail_torque: float, vehicle: VehicleParams) -> np.ndarray:
    """Generalized forces of Eq. 4.12: [f_x, f_y, tau, tau_tail] (the last only with tail).

    ``f_y`` here is the thrust's vertical component; gravity is not included.
    """
    theta = state[2]
    f_l, f_r = float(thrust[0]), float(thrust[1])
    total = f_l + f_r
    forces = [-total * np.sin(theta), total * np.cos(theta), (f_r - f_l) * vehicle.half_span]
    if vehicle.tail:
        forces.append(float(tail_torque))
    return np.array(forces)


def mass_matrix(state: np.ndarray, vehicle: VehicleParams) -> np.ndarray:
    """Inertia matrix of Eq. 4.14 (tailed vehicle), psi = theta + phi."""
    M, m, dp = vehicle.body_mass, vehicle.tail_mass, vehicle.tail_com
    psi = state[2] + state[6]
    c, s = m * dp * np.cos(psi), m * dp * np.sin(psi)
    j_tail = vehicle.tail_inertia + m * dp**2
    return np.array(
        [
            [M + m, 0.0, c, c],
            [0.0, M + m, s, s],
            [c, s, vehicle.body_inertia + j_tail, j_tail],
            [c, s, j_tail, j_tail],
        ]
    )


def accelerations(state: np.ndarray, thrust: np.ndarray, tail_torque: float, vehicle: VehicleParams) -> np.ndarray:
    """Generalized accelerations q_ddot: [a_x, a_y, theta_ddot] or [..., phi_ddot]."""
    f = generalized_forces(state, thrust, tail_torque, vehicle)
    g = vehicle.g
    if not vehicle.tail:
        M, inertia = vehicle.body_mass, vehicle.body_inertia
        return np.array([f[0] / M, f[1] / M - g, f[2] / inertia])  # 3.8-3.10
    m, dp = vehicle.tail_mass, vehicle.tail_com
    psi = state[2] + state[6]
    psi_dot = state[5] + state[7]
    rhs = np.array(
        [
            f[0] + m * dp * psi_dot**2 * np.sin(psi),
            f[1] - m * dp * psi_dot**2 * np.cos(psi) - vehicle.total_mass * g,  # erratum: gravity
            f[2] - m * g * dp * np.sin(psi),
            f[3] - m * g * dp * np.sin(psi),
        ]
    )
    return np.linalg.solve(mass_matrix(state, vehicle), rhs)


def state_derivative(state: np.ndarray, thrust: np.ndarray, tail_torque: float, vehicle: VehicleParams) -> np.ndarray:
    """d(state)/dt in SPEC order [p, theta, v, omega (, phi, phi_dot)]."""
    qdd = accelerations(state, thrust, tail_torque, vehicle)
    if not vehicle.tail:
        return np.concatenate([state[3:6], qdd])
    return np.array([state[3], state[4], state[5], qdd[0], qdd[1], qdd[2], state[7], qdd[3]])


def body_angular_acceleration(thrust: np.ndarray, tail_torque: float, vehicle: VehicleParams) -> float:
    """Eq. 4.15: theta_ddot = (d (f_r - f_l) - tau_tail) / I, exact (row 3 minus row 4 of 4.13)."""
    return (vehicle.half_span * (thrust[1] - thrust[0]) - tail_torque) / vehicle.body_inertia
