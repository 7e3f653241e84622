"""The analytic dynamics the pymunk world must converge to.

Without tail: Newton's equations 3.8-3.10. With tail: the Euler-Lagrange model
``M(q) q_ddot = rhs`` of 4.13/4.14, with SPEC's erratum applied to the second row of
4.13 (the printed row omits gravity; the potential 4.9 gives ``-(M + m) g``).

All functions are plain numpy and take *actual* rotor thrusts (after the motor lag).
:func:`integrate` solves the model tightly (scipy) under piecewise-constant inputs: the
reference the pymunk world is checked against (``tests/test_reference.py``,
``birotor bench converge``).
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


def integrate(
    start: np.ndarray,
    thrusts: np.ndarray,
    tail_torques: np.ndarray | None,
    dt: float,
    vehicle: VehicleParams,
    rtol: float = 1e-10,
    atol: float = 1e-12,
) -> np.ndarray:
    """Integrate the analytic model under piecewise-constant inputs; return the states, shape (N+1, state_dim).

    ``thrusts`` (N, 2) are *actual* rotor thrusts in N, held over control step k (as the
    world holds the motor model's output over its sub-steps); ``tail_torques`` (N,) in
    N m (ignored without tail; ``None`` = zero). Each control interval is integrated
    separately (scipy ``solve_ivp``, DOP853) so that the input jumps fall on interval
    boundaries and the tolerance holds on each smooth piece.
    """
    from scipy.integrate import solve_ivp  # scipy only where the reference solution is needed

    x0 = np.asarray(start, dtype=float)
    f = np.asarray(thrusts, dtype=float)
    if x0.shape != (vehicle.state_dim,) or not np.all(np.isfinite(x0)):
        raise ValueError(f"start must be {vehicle.state_dim} finite values {vehicle.state_names}, got {start!r}")
    if f.ndim != 2 or f.shape[1] != 2 or not np.all(np.isfinite(f)):
        raise ValueError(f"thrusts must be a finite (N, 2) array of [f_l, f_r], got shape {f.shape}")
    n = f.shape[0]
    tau = np.zeros(n) if tail_torques is None else np.asarray(tail_torques, dtype=float)
    if tau.shape != (n,) or not np.all(np.isfinite(tau)):
        raise ValueError(f"tail_torques must be {n} finite values (one per thrust row), got shape {tau.shape}")
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive finite number, got {dt!r}")
    out = np.empty((n + 1, vehicle.state_dim))
    out[0] = x0
    x = x0
    for k in range(n):
        thrust_k, tau_k = f[k], float(tau[k])
        sol = solve_ivp(
            lambda _t, s, fk=thrust_k, tk=tau_k: state_derivative(s, fk, tk, vehicle),
            (0.0, dt),
            x,
            method="DOP853",
            rtol=rtol,
            atol=atol,
        )
        if not sol.success:
            raise RuntimeError(f"reference integration failed in control step {k}: {sol.message}")
        x = sol.y[:, -1]
        out[k + 1] = x
    return out
