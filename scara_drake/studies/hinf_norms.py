"""The H-infinity claim as a check that can fail: the linearized closed loop's H-infinity norm
from a disturbance w to the weighted error z = [Q^1/2 e; R^1/2 u], at frozen operating points
along the references, against the design's rho (eq. 84-90, section 4).

For the state-feedback game the design solves (``design="consistent"``, ERRATA E26),

    A^T P + P A + Q - P (B R^-1 B^T - L L^T / rho^2) P = 0,   u = -K e,  K = R^-1 B^T P,

guarantees ||T_wz||_inf < rho for w entering through L at the frozen point (A, B): the paper's
claim that "the H-infinity tracking performance criterion is satisfied" (section 4.3, eq.
99-100) in the form it can be checked. Two channels are measured:

* ``design``: w through the design's L (the paper's L = I on the 8 states, or the torque
  channel with ``L="torque"``), z with the design's Q and R: the quantity rho bounds;
* ``torque``: w a generalized force on the joints (N m, N: B_phys = the velocity rows of
  M^-1), the same z: what the robot's torque disturbances meet.

Each channel is evaluated twice: with the true state (the design's own assumption) and
through the filter (the loop the robot runs: the filter's steady-state gain at the point, the
discrete-time loop at Ts with the torque held over the period). The norm of a continuous loop
is computed by bisection on the Hamiltonian test (gamma > ||T||_inf iff H(gamma) has no
eigenvalue on the imaginary axis, A_cl stable; scipy.linalg.eigvals), that of the sampled loop
by a frequency sweep on the unit circle (2000 log-spaced frequencies to Nyquist, refined at
the peak), and both report the peak frequency.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla

from scara_drake.base.errors import ConfigError, RiccatiError
from scara_drake.base.state import POSITION_INDICES
from scara_drake.control.riccati import min_feasible_rho, solve_hinf_riccati


def _sqrtm_psd(M) -> np.ndarray:
    w, V = np.linalg.eigh(0.5 * (M + M.T))
    return (V * np.sqrt(np.clip(w, 0.0, None))) @ V.T


def hinf_norm_continuous(A, B, C, D=None, rtol: float = 1e-6) -> tuple[float, float]:
    """(||C (sI - A)^-1 B + D||_inf, peak frequency [rad/s]) of a stable continuous system,
    by bisection on the Hamiltonian's imaginary-axis eigenvalues (D = 0: the loops here).
    Raises ConfigError when A is not stable (the norm is infinite)."""
    A, B, C = (np.asarray(m, float) for m in (A, B, C))
    if D is not None and np.any(np.asarray(D) != 0):
        raise ConfigError("hinf_norm_continuous: D = 0 only (the loops here are strictly proper)")
    if np.max(np.linalg.eigvals(A).real) >= 0:
        raise ConfigError("the closed loop is not stable at this point: its H-infinity norm is infinite")
    # a lower bound and the peak's neighbourhood from a coarse sweep
    omegas = np.concatenate([[0.0], np.logspace(-2, 4, 400)])
    gains = [np.linalg.svd(C @ np.linalg.solve(1j * w * np.eye(len(A)) - A, B), compute_uv=False)[0] for w in omegas]
    k = int(np.argmax(gains))
    lo, peak = float(gains[k]), float(omegas[k])
    hi = 2.0 * lo + 1e-12
    n = len(A)

    def imaginary(gamma):
        H = np.block([[A, B @ B.T / gamma**2], [-C.T @ C, -A.T]])
        ev = sla.eigvals(H)
        on_axis = ev[np.abs(ev.real) < 1e-8 * max(1.0, np.abs(ev).max())]
        return on_axis.imag[on_axis.imag >= 0]

    while len(imaginary(hi)):
        hi *= 2.0
    while hi - lo > rtol * hi:
        mid = 0.5 * (lo + hi)
        axis = imaginary(mid)
        if len(axis):
            lo = mid
            for w in axis:  # the norm is reached between these frequencies: keep the best seen
                g = np.linalg.svd(C @ np.linalg.solve(1j * w * np.eye(n) - A, B), compute_uv=False)[0]
                if g > lo:
                    lo, peak = float(g), float(w)
        else:
            hi = mid
    return hi, peak


def hinf_norm_discrete(A, B, C, Ts: float, points: int = 2000) -> tuple[float, float]:
    """(max over the unit circle of sigma_max(C (zI - A)^-1 B), its frequency [rad/s]) of a
    stable discrete system sampled at Ts, from a log-spaced sweep refined at its peak."""
    A, B, C = (np.asarray(m, float) for m in (A, B, C))
    if np.max(np.abs(np.linalg.eigvals(A))) >= 1.0:
        raise ConfigError("the sampled closed loop is not stable at this point: its H-infinity norm is infinite")
    n = len(A)
    nyquist = np.pi / Ts

    def gain(w):
        return np.linalg.svd(C @ np.linalg.solve(np.exp(1j * w * Ts) * np.eye(n) - A, B), compute_uv=False)[0]

    omegas = np.concatenate([[0.0], np.logspace(-2, np.log10(nyquist), points)])
    gains = np.array([gain(w) for w in omegas])
    k = int(np.argmax(gains))
    a, b = omegas[max(k - 1, 0)], omegas[min(k + 1, len(omegas) - 1)]
    fine = np.linspace(a, b, 201)
    fine_gains = np.array([gain(w) for w in fine])
    j = int(np.argmax(fine_gains))
    return float(max(fine_gains[j], gains[k])), float(fine[j] if fine_gains[j] >= gains[k] else omegas[k])


def design_loop(controller, x, u):
    """The frozen point's matrices: (A, B_design, K, P, B_torque) of an H-infinity controller
    at (x, u) (paper order), B_torque the velocity rows of M^-1 (the plant's own input)."""
    A, B = controller.linearized(np.asarray(x, float), np.asarray(u, float))
    P = solve_hinf_riccati(A, B, controller.Q, controller.R, controller.rho, controller.L,
                           input_factor=controller.input_factor)
    K = controller.solver.gain(B, P)
    _, B_torque = controller.model.jacobians(np.asarray(x, float), np.asarray(u, float))
    return A, B, K, P, B_torque


def state_feedback_loop(controller, x, u):
    """(A_cl, C_z, B_torque) of the state-feedback loop at (x, u): x' = A_cl x + B w,
    z = C_z x = [Q^1/2 e; R^1/2 u_design]."""
    A, B, K, P, B_torque = design_loop(controller, x, u)
    return A - B @ K, np.vstack([_sqrtm_psd(controller.Q), -_sqrtm_psd(controller.R) @ K]), B_torque


def state_feedback_norms(controller, x, u) -> dict:
    """||T_wz||_inf with the true state at (x, u): the design channel (w through L) and the
    torque channel, z = [Q^1/2 e; R^1/2 u_design]."""
    Acl, Cz, B_torque = state_feedback_loop(controller, x, u)
    design, w_design = hinf_norm_continuous(Acl, controller.L, Cz)
    torque, w_torque = hinf_norm_continuous(Acl, B_torque, Cz)
    return {"design": design, "design_peak_rad_s": w_design, "torque": torque, "torque_peak_rad_s": w_torque}


def _discretize(A, B, Ts):
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A * Ts, B * Ts
    E = sla.expm(M)
    return E[:n, :n], E[:n, n:]


def filtered_norms(controller, estimator, x, u) -> dict:
    """||T_wz||_inf of the sampled loop through the filter at (x, u): the plant held over Ts,
    the filter's steady-state gain (its Qn, R; the forces it estimates taken off the torque as
    the controller does), u_k = -M K x_hat_k - d_hat_k. The design channel's w enters through L,
    the torque channel's through B_torque, both held over the period."""
    A, B, K, P, B_torque = design_loop(controller, x, u)
    Ts = controller.Ts
    n = 8
    nf = getattr(estimator, "nf", 0) if getattr(estimator, "forces", False) else 0
    N = n + nf
    # the filter's linear model: x' = A x + B_t (u + d), d' = dd (irw), dd' = 0
    Fa = np.zeros((N, N))
    Fa[:n, :n] = A
    Ga = np.zeros((N, 4))
    Ga[:n] = B_torque
    if nf:
        Fa[:n, n:n + 4] = B_torque
        if nf == 8:
            Fa[n:n + 4, n + 4:n + 8] = np.eye(4)
    Phi_a, Gam_a = _discretize(Fa, Ga, Ts)
    Ca = np.zeros((4, N))
    Ca[np.arange(4), POSITION_INDICES] = 1.0
    Qn = np.asarray(estimator.Qn, float)[:N, :N]
    Rn = np.asarray(estimator.Rn, float)
    try:
        Pf = sla.solve_discrete_are(Phi_a.T, Ca.T, Qn + 1e-300 * np.eye(N), Rn)
    except (np.linalg.LinAlgError, ValueError) as err:
        raise RiccatiError(f"the filter's steady state does not exist at this point: {err}") from err
    Kf = Pf @ Ca.T @ np.linalg.inv(Ca @ Pf @ Ca.T + Rn)
    # the controller's torque gain on x_hat, and -1 on d_hat (+ Ts/2 dd_hat: its midpoint)
    Kt = controller.torque_gain(K, x)
    G = np.zeros((4, N))
    G[:, :n] = -Kt
    if nf:
        G[:, n:n + 4] = -np.eye(4)
        if nf == 8:
            G[:, n + 4:] = -0.5 * Ts * np.eye(4)
    Phi, Gam = Phi_a[:n, :n], Gam_a[:n]
    # xi = [x_k; z_hat^-_k]; z_hat_k = z_hat^- + Kf (C x - Ca z_hat^-); u_k = G z_hat_k
    C = np.zeros((4, n))
    C[np.arange(4), POSITION_INDICES] = 1.0
    F1, F2 = G @ Kf @ C, G @ (np.eye(N) - Kf @ Ca)
    top = np.hstack([Phi + Gam @ F1, Gam @ F2])
    bottom = np.hstack([Phi_a @ Kf @ C + Gam_a @ F1, Phi_a @ (np.eye(N) - Kf @ Ca) + Gam_a @ F2])
    Acl = np.vstack([top, bottom])
    # z: [Q^1/2 e; R^1/2 u_design], u_design = M^-1 u for the scheduled design (the acceleration)
    Minv = controller.model.mass_matrix_inverse(np.asarray(x)[POSITION_INDICES]) if controller.scheduled \
        else np.eye(4)
    Rh = _sqrtm_psd(controller.R)
    Cz = np.vstack([np.hstack([_sqrtm_psd(controller.Q), np.zeros((n, N))]),
                    Rh @ Minv @ np.hstack([F1, F2])])
    out = {}
    for name, Bw in (("design", controller.L), ("torque", B_torque)):
        _, Gw = _discretize(A, Bw, Ts)  # w held over the period, entering the plant only
        Bcl = np.vstack([Gw, np.zeros((N, Bw.shape[1]))])
        norm, peak = hinf_norm_discrete(Acl, Bcl, Cz, Ts)
        out[name], out[f"{name}_peak_rad_s"] = norm, peak
    return out


def operating_points(trajectory, model, count: int = 12):
    """``count`` (t, x, u) along ``trajectory``: x its state, u its inverse-dynamics torque."""
    from scara_drake.base.state import join

    times = np.linspace(0.0, trajectory.duration, count)
    q, qd, qdd = trajectory.evaluate(times)
    return [(float(t), join(q[k], qd[k]), model.inverse_dynamics(q[k], qd[k], qdd[k])) for k, t in enumerate(times)]


def injected_sine_gain(scenario, controller_name: str, controller, model, joint: int, frequency_rad_s: float,
                       amplitude: float, duration: float = 4.0) -> dict:
    """A simulated check of the torque channel: the robot at rest at mid-range on a constant
    reference (zero initial error, V(t0) = 0), a sine of ``amplitude`` at ``frequency_rad_s``
    on ``joint`` (1-based) through the station's disturbance port, the filter and the
    controller as they run. Returns gamma^2 = int (e'Qe + u_d'R u_d) dt / int |w|^2 dt over the
    second half (the transient of the sine's start gone), u_d the design's input (M^-1 (u -
    u_ref) for the scheduled design). ``controller`` and ``model`` are the loop's (built on the
    same scenario): their Q, R and mass matrix weight the run's error and torque."""
    from pydrake.trajectories import PiecewisePolynomial

    from scara_drake.sim.simulate import simulate

    q = model.params.q_mid
    hold = PiecewisePolynomial.ZeroOrderHold([0.0, duration], np.column_stack([q, q]))
    sine = {"kind": "sine", "joint": int(joint), "amplitude": float(amplitude),
            "frequency_hz": float(frequency_rad_s) / (2 * np.pi), "phase_rad": 0.0}
    r = simulate(scenario.replace(controller=controller_name, duration_s=duration, disturbance=[sine],
                                  initial_q=[float(v) for v in q]),
                 reference=hold, figures=False)
    t = np.asarray(r.t)
    w = t >= 0.5 * duration
    e = np.asarray(r.x - r.x_ref)[w]
    u_ref = model.inverse_dynamics(q, np.zeros(4), np.zeros(4))
    du = np.asarray(r.u)[w] - u_ref
    if getattr(controller, "scheduled", False):
        du = du @ np.linalg.inv(model.mass_matrix(q)).T
    Q, R = controller.Q, controller.R
    z2 = np.einsum("ni,ij,nj->n", e, Q, e) + np.einsum("ni,ij,nj->n", du, R, du)
    wv = amplitude * np.sin(frequency_rad_s * t[w])
    gamma2 = float(np.sum(z2) / np.sum(wv**2))
    return {"gamma2": gamma2, "joint": int(joint), "frequency_rad_s": float(frequency_rad_s),
            "amplitude": float(amplitude), "window_s": [0.5 * duration, duration]}


def peak_direction(controller, x, u, peak_rad_s: float) -> tuple[float, int]:
    """(frequency >= 0.5 rad/s, 1-based joint): ``peak_rad_s`` (the torque channel's peak of
    the loop through the filter), and the joint with the largest entry of the input direction
    there (the right singular vector, torque units) of the state-feedback loop: the filtered
    loop has the same input directions to within the filter's lag."""
    w = max(float(peak_rad_s), 0.5)
    Acl, Cz, B_torque = state_feedback_loop(controller, x, u)
    G = Cz @ np.linalg.solve(1j * w * np.eye(8) - Acl, B_torque)
    _, _, Vh = np.linalg.svd(G)
    return w, int(np.argmax(np.abs(Vh[0]))) + 1


def check(scenario, controller_name: str, references=None, points: int = 12, sine: bool = True) -> dict:
    """The attenuation check of ``controller_name`` (an H-infinity controller) on the
    scenario's filter: per reference, the linearized norms at ``points`` frozen points; the
    verdict ``holds``: the design channel's norm, through the filter, stays below rho at every
    point (a state-feedback loop at or below rho is the design's guarantee; through the filter
    it is not guaranteed, and a slow filter breaks it); with ``sine``, the injected-sine run at
    the torque channel's peak frequency at mid-range."""
    from scara_drake.base.errors import ScenarioError
    from scara_drake.control.tuning import mid_range_point
    from scara_drake.robot.reference import setpoint_names
    from scara_drake.sim.closed_loop import build_closed_loop, reference_trajectory

    loop = build_closed_loop(scenario.replace(controller=controller_name), log=False)
    controller, estimator = loop.controller, loop.estimator
    if not hasattr(controller, "solver") or not hasattr(controller, "linearized"):
        raise ScenarioError(f"controller {controller_name!r} has no H-infinity design (Q, R, L, rho) to check")
    if estimator is None:
        raise ScenarioError(f"controller {controller_name!r} reads the true state: there is no filter to check")
    model = loop.model
    rows, worst = [], {"sf_design": 0.0, "sf_torque": 0.0, "design": 0.0, "torque": 0.0}
    failures = []
    for name in references or setpoint_names():
        trajectory = reference_trajectory(name, scenario)
        for t, x, u in operating_points(trajectory, model, points):
            try:
                sf = state_feedback_norms(controller, x, u)
                fl = filtered_norms(controller, estimator, x, u)
            except (RiccatiError, ConfigError) as err:
                failures.append({"reference": name, "t": t, "error": str(err)})
                continue
            rows.append({"reference": name, "t": t, "state_feedback": sf, "filtered": fl})
            for key, value in (("sf_design", sf["design"]), ("sf_torque", sf["torque"]), ("design", fl["design"]),
                               ("torque", fl["torque"])):
                worst[key] = max(worst[key], value)
    rho = float(controller.rho)
    x_mid, u_mid = mid_range_point(model)
    A_mid, B_mid = controller.linearized(x_mid, u_mid)
    try:
        rho_min = float(min_feasible_rho(A_mid, B_mid, controller.Q, controller.R, controller.L,
                                         input_factor=controller.input_factor))
    except RiccatiError:
        rho_min = None
    channel = getattr(controller, "channel", "states")
    out = {"controller": controller_name, "rho": rho, "rho2": rho**2, "rho_min_mid_range": rho_min,
           "channel": channel, "channel_L": "I (the 8 states, eq. 84)" if channel == "states" else
           "the velocity rows (w a generalized force, acceleration-normalized)",
           "points": rows, "failed_points": failures,
           "hinf_norm_design_channel": worst["design"], "hinf_norm_torque_channel": worst["torque"],
           "hinf_norm_design_channel_state_feedback": worst["sf_design"],
           "hinf_norm_torque_channel_state_feedback": worst["sf_torque"],
           "holds_state_feedback": not failures and worst["sf_design"] < rho,
           "holds": not failures and worst["design"] < rho,
           "norm_method": "continuous: Hamiltonian bisection (scipy.linalg.eigvals); sampled loop with the "
                          "filter: frequency sweep on the unit circle (2000 points, refined)"}
    if sine and not failures:
        x, u = x_mid, u_mid
        fl = filtered_norms(controller, estimator, x, u)
        # the sine at the torque channel's peak, on the joint its input direction favours most,
        # at 1 % of that joint's effort limit
        peak, joint = peak_direction(controller, x, u, fl["torque_peak_rad_s"])
        amplitude = 0.01 * float(model.params.effort_limit[joint - 1])
        run = injected_sine_gain(scenario, controller_name, controller, model, joint=joint, frequency_rad_s=peak,
                                 amplitude=amplitude)
        run["linear_norm2_torque_channel_mid_range"] = fl["torque"] ** 2
        out["injected_sine"] = run
        out["gamma2"] = run["gamma2"]
    return out
