"""The one base class of every controller: ports, zero-order hold, clamping, the non-finite
guard and named counters.

The H-infinity controller (sections 3-4), the flatness controller (section 6) and the
baselines (computed torque, LQR, PD) all subclass :class:`HeldTorqueController`; the
contract it implements is tested once, over the registry (tests/test_controller_contract.py).
"""

from __future__ import annotations

import functools

import numpy as np
from pydrake.common.containers import namedview
from pydrake.systems.framework import LeafSystem

from scara_drake.base.errors import ConfigError
from scara_drake.base.release import weak_callbacks
from scara_drake.base.state import join, paper_from_drake, split
from scara_drake.kernels.compiled import kernels

#: Counters every controller keeps (subclasses append theirs with ``COUNTERS``).
BASE_COUNTERS = ("updates", "nonfinite_outputs", "saturated_updates")
_ZERO4 = np.zeros(4)
_ZERO4.flags.writeable = False


def diagonal_gain(value, name: str) -> np.ndarray:
    """A gain given as a scalar or 4 values -> 4 finite values > 0 (the diagonal)."""
    k = np.broadcast_to(np.asarray(value, dtype=float), (4,)).copy()
    if not np.all(np.isfinite(k)) or np.any(k <= 0):
        raise ConfigError(f"{name} = {value!r}: the diagonal gains must be finite and > 0")
    return k


def gain_matrix(value, name: str) -> np.ndarray:
    """A gain given as a scalar, 4 values (the diagonal) or a symmetric positive definite
    4 x 4 matrix -> the 4 x 4 matrix."""
    k = np.asarray(value, dtype=float)
    if k.ndim < 2:
        return np.diag(diagonal_gain(k, name))
    if k.shape != (4, 4) or not np.all(np.isfinite(k)) or not np.allclose(k, k.T, rtol=1e-12, atol=0.0):
        raise ConfigError(f"{name}: a 4 x 4 gain matrix must be finite and symmetric, got shape {k.shape}")
    if np.linalg.eigvalsh(0.5 * (k + k.T)).min() <= 0:
        raise ConfigError(f"{name}: the gain matrix must be positive definite")
    return 0.5 * (k + k.T)


def mid_range_state(model) -> np.ndarray:
    """x at the middle of the joint ranges, at rest (the nominal point of the default gains)."""
    return join(model.params.q_mid, np.zeros(4))


@weak_callbacks  # no cycle through C++ that the collector cannot free (release.py)
class HeldTorqueController(LeafSystem):
    """A controller sampled every Ts whose torque is held until the next sample.

    Input ports ``x_hat`` (8) and ``x_ref`` (8), both in Drake's [q; v] as every pydrake
    system's, ``a_ref`` (4, reference joint accelerations) and, optional, the estimator's
    model of the robot: ``theta_hat`` (9,
    p1..p5, b1..b4: the law uses the model at these parameters) and ``d_hat`` (4, generalized
    disturbance forces: the law's torque is reduced by them). Unconnected (and not fixed),
    they mean the nominal model and no disturbance. Output ports ``u`` (4) and ``V`` (1, the
    law's Lyapunov function), both ``DeclareStateOutputPort``: the torque computed at t_k is
    held on [t_k, t_k + Ts), so there is no direct feedthrough and no algebraic loop with the
    estimator.

    Discrete state: ``u``, ``V`` and one ``memory`` vector [a_ref of the previous update (4),
    the counters, the law's own state (``law_state_size`` values, e.g. the H-inf gain and
    Riccati solution)]; :meth:`counters` names the counters (``COUNTERS``, a namedview).

    Subclasses implement :meth:`control` ``(x_hat, x_ref, a_ref, model) -> (u, V)``, or
    override :meth:`law` when they need more (the previous torque, their own state, counters);
    both receive the states in the paper's order (eq. 11), as :class:`~scara_drake.robot.model.ScaraModel`
    takes them.
    ``model`` is the :class:`~scara_drake.robot.model.ScaraModel` at the estimated parameters
    (``self.model``, the nominal one, without an estimate).

    Run-time safety: a non-finite torque is replaced by the last finite one (or zero) and
    counted (``nonfinite_outputs``); a non-finite V keeps the last V; torques are clamped to
    ``u_limit`` (default: the URDF effort limits, which the plant enforces anyway, so the
    torque recorded is the torque applied) and a clamped update is counted
    (``saturated_updates``). ``actuated`` zeroes the torques of absent actuators.

    ``midpoint`` (default True): the torque computed at t_k is applied over [t_k, t_k + Ts),
    so :meth:`law` evaluates :meth:`control` at the middle of that interval (:meth:`midpoint`):
    the reference extrapolated with its derivatives, its acceleration linearly from the
    previous sample, the estimate predicted by the model with the torque held over the last
    period. Evaluated at t_k, the sampled loop lags by half a sample (measured on setpoint3
    without noise, computed torque, 2nd-half RMSE of theta1: 5.2e-5 rad at t_k, 8.3e-7 rad at
    the midpoint). The first update, which has no previous sample, is evaluated at t_0.
    """

    COUNTERS = BASE_COUNTERS

    def __init__(self, model, *, Ts: float = 1e-3, u_limit=None, u0=None,
                 actuated=(True, True, True, True), midpoint: bool = True,
                 name: str = "controller", law_state_size: int = 0, law_state0=None):
        super().__init__()
        self.set_name(name)
        if not (np.isfinite(Ts) and Ts > 0):
            raise ConfigError(f"Ts = {Ts!r}: the sampling period must be finite and > 0")
        self.model = model
        self.Ts = float(Ts)
        self.actuated = np.asarray(actuated, dtype=bool)
        if self.actuated.shape != (4,) or not self.actuated.any():
            raise ConfigError(f"actuated = {actuated!r}: four booleans, at least one True")
        limit = model.params.effort_limit if u_limit is None else u_limit
        self.u_limit = np.broadcast_to(np.asarray(limit, dtype=float), (4,)).copy()
        if np.any(~(self.u_limit > 0)):
            raise ConfigError(f"u_limit = {u_limit!r}: must be > 0")
        self.use_midpoint = bool(midpoint)
        u0 = np.zeros(4) if u0 is None else np.asarray(u0, dtype=float).reshape(4)

        self._x_hat = self.DeclareVectorInputPort("x_hat", 8)
        self._x_ref = self.DeclareVectorInputPort("x_ref", 8)
        self._a_ref = self.DeclareVectorInputPort("a_ref", 4)
        self._theta_hat = self.DeclareVectorInputPort("theta_hat", 9)
        self._d_hat = self.DeclareVectorInputPort("d_hat", 4)
        self._estimated = (None, model)  # (theta bytes, the model at that theta): one per estimate
        self._u = self.DeclareDiscreteState(u0)
        self._V = self.DeclareDiscreteState(1)
        self._nc = len(self.COUNTERS)
        self.Counters = namedview(f"{type(self).__name__}Counters", self.COUNTERS)
        law0 = np.zeros(law_state_size) if law_state0 is None else np.asarray(law_state0, float).ravel()
        if law0.size != law_state_size:
            raise ConfigError(f"law_state0 has {law0.size} values, law_state_size is {law_state_size}")
        self._memory = self.DeclareDiscreteState(np.concatenate([np.zeros(4 + self._nc), law0]))
        self.DeclareStateOutputPort("u", self._u)
        self.DeclareStateOutputPort("V", self._V)
        self.DeclarePeriodicDiscreteUpdateEvent(period_sec=self.Ts, offset_sec=0.0, update=self._update)
        self._theta_nominal = np.ascontiguousarray(self.model.theta_params, dtype=float)
        self._kernel_step = None
        self._guard_settings = np.concatenate([self.u_limit, self.actuated.astype(float)])

    def _use_kernel(self, step) -> None:
        """Compute every update with ``step(x_hat, x_ref, a_ref, theta, d_hat, u, V, memory)``,
        a kernel that updates this system's discrete state in place (:mod:`scara_drake.kernels.laws`):
        one call per update instead of :meth:`law` and the Python side of :meth:`_update`."""
        self._kernel_step = step

    def _use_acceleration_law(self, law: float, gain1, gain2) -> None:
        """The update and :meth:`acceleration_law` by :func:`scara_drake.kernels.laws.acceleration_law`
        (computed torque, ``law`` 0, or flatness, 1) with these gains."""
        self._law_cfg = np.concatenate([[law, self.Ts, self.model.params.g, float(self.use_midpoint)], gain1, gain2,
                                        self.u_limit, self.actuated.astype(float)])
        self._use_kernel(functools.partial(kernels().acceleration_law_step, self._law_cfg))

    def acceleration_law(self, x_hat, x_ref, a_ref, model=None):
        """(u, V) of the acceleration law set by :meth:`_use_acceleration_law`, on ``model``."""
        out = np.empty(5)
        f = np.ascontiguousarray
        kernels().acceleration_law_into(self._law_cfg, f(x_hat, float), f(x_ref, float), f(a_ref, float),
                                        f((model or self.model).theta_params, float), out)
        return out[:4], float(out[4])

    # ---------------------------------------------------------------- the law
    def control(self, x_hat, x_ref, a_ref, model=None):  # pragma: no cover - interface
        """(u, V): the torque (4) before masking, the disturbance and clamping, and the Lyapunov
        function, on ``model`` (default: the nominal ``self.model``)."""
        raise NotImplementedError

    def law(self, x_hat, x_ref, a_ref, a_prev, u_prev, law_state, counters, model, d_hat):
        """(u, V) at t_k, before the disturbance estimate is taken off. ``a_prev`` is the
        previous update's a_ref (None at the first update), ``u_prev`` the torque held until
        now, ``law_state`` this controller's own state (a writable view, stored after the
        update), ``counters`` the writable named counters, ``model`` the model at the estimated
        parameters, ``d_hat`` the estimated disturbance forces (the robot feels u + d).
        The default: :meth:`control` at the middle of the hold interval."""
        if self.use_midpoint and a_prev is not None:
            x_hat, x_ref, a_ref = self.midpoint(x_hat, x_ref, a_ref, a_prev, u_prev + d_hat, model)
        return self.control(x_hat, x_ref, a_ref, model)

    def estimated_model(self, context):
        """(model at theta_hat, d_hat) from the optional inputs (the nominal model and zeros
        when they are not connected)."""
        model = self.model
        if self._theta_hat.HasValue(context):
            theta = self._theta_hat.Eval(context)
            if not np.array_equal(theta, model.theta_params):
                key = theta.tobytes()
                if self._estimated[0] != key:
                    self._estimated = (key, self.model.with_theta(theta))
                model = self._estimated[1]
        d_hat = self._d_hat.Eval(context) if self._d_hat.HasValue(context) else _ZERO4
        return model, d_hat

    def _update(self, context, discrete_state):
        if self._kernel_step is not None:  # the packaged laws: the whole update in one kernel call
            theta = self._theta_hat.Eval(context) if self._theta_hat.HasValue(context) else self._theta_nominal
            d_hat = self._d_hat.Eval(context) if self._d_hat.HasValue(context) else _ZERO4
            self._kernel_step(self._x_hat.Eval(context), self._x_ref.Eval(context), self._a_ref.Eval(context), theta,
                              d_hat, discrete_state.get_mutable_value(0), discrete_state.get_mutable_value(1),
                              discrete_state.get_mutable_value(2))
            return
        # a law written in Python (a user's control() or law()), in the paper's order; the guard is the kernels'
        x_hat, x_ref = paper_from_drake(self._x_hat.Eval(context)), paper_from_drake(self._x_ref.Eval(context))
        a_ref = self._a_ref.Eval(context)
        u, V, memory = (discrete_state.get_mutable_value(i) for i in range(3))
        counters = self.Counters(memory[4:4 + self._nc])
        counters.updates += 1
        a_prev = None if counters.updates == 1 else memory[:4].copy()
        model, d_hat = self.estimated_model(context)
        with np.errstate(all="ignore"):  # a non-finite estimate is caught by the guard, not warned about
            u_law, V_law = self.law(x_hat, x_ref, a_ref, a_prev, u.copy(), memory[4 + self._nc:], counters, model,
                                    d_hat)
            command = np.asarray(u_law, dtype=float).reshape(4) - d_hat  # the robot feels u + d: command u - d_hat
        kernels().guard_into(np.ascontiguousarray(command), np.array([float(V_law)]), self._guard_settings,
                             np.ascontiguousarray(a_ref, dtype=float), u, V, memory)

    def midpoint(self, x_hat, x_ref, a_ref, a_prev, u_prev, model=None):
        """(x, x_ref, a_ref) half a period ahead, at t_k + Ts/2 (:func:`scara_drake.kernels.laws.midpoint`):
        x + Ts/2 x'(x, u_prev) on the model, the reference by its Taylor expansion,
        a_ref + (a_ref - a_prev) / 2."""
        m = model or self.model
        out = np.empty(20)
        f = np.ascontiguousarray
        kernels().midpoint_into(f(x_hat, float), f(x_ref, float), f(a_ref, float), f(a_prev, float),
                                f(u_prev, float), f(m.theta_params, float), np.array([m.params.g, self.Ts]), out)
        return out[0:8], out[8:16], out[16:20]

    # ---------------------------------------------------------------- inspection
    def counters(self, context) -> dict:
        """The run-time counters (name -> count) from this system's (sub)context."""
        memory = context.get_discrete_state(self._memory).get_value()
        return {name: int(v) for name, v in zip(self.COUNTERS, memory[4:4 + self._nc])}

    def set_held_torque(self, context, u) -> None:
        """Set the torque held until the next update (what the law takes as u_prev, the
        linearization's input for the H-infinity controller)."""
        context.get_mutable_discrete_state(self._u).SetFromVector(np.asarray(u, dtype=float).reshape(4))

    def law_state(self, context) -> np.ndarray:
        """This controller's own state (a copy) from its (sub)context."""
        return context.get_discrete_state(self._memory).get_value()[4 + self._nc:].copy()

    def closed_loop_jacobian(self, x, h: float = 1e-6) -> np.ndarray:
        """d/dx of the continuous closed loop x' = f(x) + g(x) u(x, x_ref, 0) about the rest
        point x_ref = (q, 0) of ``x``, on the model, by central differences (paper order)."""
        x_ref = join(split(np.asarray(x, dtype=float))[0], np.zeros(4))

        def rhs(xi):
            u, _ = self.control(xi, x_ref, np.zeros(4))
            return self.model.xdot(xi, np.where(self.actuated, u, 0.0))

        return central_jacobian(rhs, x_ref, h)

    def check_feasible(self, x, u=None, max_pole_ts: float = 0.5) -> float:
        """Raise ``ConfigError`` if the fastest closed-loop pole p at rest at ``x`` gives
        |p| Ts > ``max_pole_ts`` (a loop sampled at Ts cannot follow it); returns |p| [rad/s].
        ``u`` is accepted for the H-inf controller's signature and ignored."""
        poles = np.linalg.eigvals(self.closed_loop_jacobian(x))
        return check_sampled_pole(float(np.abs(poles).max()), self.Ts, max_pole_ts, "lower the gains or shorten Ts")


def central_jacobian(rhs, x, h: float = 1e-6) -> np.ndarray:
    """d rhs / dx (8 x 8) at x by central differences of step h."""
    J = np.empty((8, 8))
    for i in range(8):
        d = np.zeros(8)
        d[i] = h
        J[:, i] = (rhs(x + d) - rhs(x - d)) / (2 * h)
    return J


def check_sampled_pole(fastest: float, Ts: float, max_pole_ts: float, remedy: str) -> float:
    """Raise ConfigError when the fastest closed-loop pole times Ts exceeds ``max_pole_ts``."""
    if fastest * Ts > max_pole_ts:
        raise ConfigError(
            f"the fastest closed-loop pole ({fastest:.4g} rad/s) times Ts = {Ts:g} s is "
            f"{fastest * Ts:.3g} > {max_pole_ts}: the sampled loop would be unstable; {remedy}")
    return fastest
