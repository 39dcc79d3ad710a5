"""What the true robot meets beyond its parameters, as Drake systems of the station (issue #22).

None of these is in any model of the package, so they test the estimator and the controllers
outside the class they identify:

* :func:`add_disturbance_source`: the scenario's external generalized forces (sines, steps,
  band-limited noise), summed into one 4-vector [N m, N m, N, N m];
* :func:`add_coulomb_friction`: Coulomb friction -c sat(v / v_s) from the plant's state;
* :func:`add_actuators`: the actuator stage, clamping the command to the effort limits
  (``torque-limit`` faults lower them) and delaying it;
* :class:`PayloadSchedule`: payload changes at given times, written into the plant's
  context (its mass parameters): ``MultibodyPlant.CalcTotalMass`` shows them.

Sines, steps, the friction, the clamp and the delay are Drake's C++ primitives, so the
integrator's stages run no Python for them; the noise is one Python update per sample.
"""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import LeafSystem
from pydrake.systems.primitives import (
    Adder,
    DiscreteTimeDelay,
    MatrixGain,
    Saturation,
    Sine,
    TrajectorySource,
)
from pydrake.trajectories import PiecewisePolynomial

from scara_drake.base.errors import ConfigError
from scara_drake.robot.plant import apply_parameters
from scara_drake.sim.actuator import ActuatorLimiter
from scara_drake.sim.scenario import delay_steps

#: the noise disturbance's stream, apart from the sensor's (the sensor draws from [seed, block])
NOISE_STREAM = 0x5CA4A
_BLOCK = 4096


class BandLimitedNoise(LeafSystem):
    """Zero-mean Gaussian forces of standard deviation ``std`` per channel, band-limited by a
    first-order filter of corner ``bandwidth_hz``: y(k+1) = a y(k) + sqrt(1 - a^2) std w(k),
    a = exp(-2 pi f_c Ts), w(k) white with unit variance, held over each period (a discrete
    state, so the plant's integration runs no Python). Its stationary standard deviation is
    ``std``, and it starts in its stationary distribution. Sample k is a pure function of
    (seed, k), as the sensor's noise."""

    def __init__(self, std, bandwidth_hz, seed: int, Ts: float):
        super().__init__()
        self.set_name("disturbance_noise")
        self.std = np.asarray(std, float)
        self.a = np.exp(-2.0 * np.pi * np.asarray(bandwidth_hz, float) * Ts)
        self.b = np.sqrt(1.0 - self.a**2) * self.std
        self.seed, self.Ts, self._blocks = int(seed), float(Ts), {}
        self._y = self.DeclareDiscreteState(self.std * self._white(0))
        self._k = self.DeclareDiscreteState(1)
        self.DeclareStateOutputPort("y", self._y)
        self.DeclarePeriodicDiscreteUpdateEvent(self.Ts, 0.0, self._update)

    def _white(self, k: int) -> np.ndarray:
        block, offset = divmod(int(k), _BLOCK)
        table = self._blocks.get(block)
        if table is None:
            table = np.random.default_rng([self.seed, NOISE_STREAM, block]).standard_normal((_BLOCK, self.std.size))
            self._blocks = {block: table}
        return table[offset]

    def _update(self, context, discrete_state):
        k = int(context.get_discrete_state(self._k).get_value()[0]) + 1
        y = self.a * context.get_discrete_state(self._y).get_value() + self.b * self._white(k)
        discrete_state.get_mutable_vector(self._y).SetFromVector(y)
        discrete_state.get_mutable_vector(self._k).SetFromVector([k])


def _on_joints(builder, name: str, port, joints):
    """The output of a MatrixGain (4, n) that puts component i of ``port`` on joint
    ``joints[i]`` (1-based)."""
    T = np.zeros((4, len(joints)))
    for i, j in enumerate(joints):
        T[j - 1, i] = 1.0
    gain = builder.AddNamedSystem(name, MatrixGain(T))
    builder.Connect(port, gain.get_input_port())
    return gain.get_output_port()


def add_disturbance_source(builder, disturbances, seed: int, Ts: float, horizon_s: float):
    """The scenario's disturbances (:class:`~scara_drake.sim.scenario.DisturbanceConfig`) as one
    output port (4) of systems added to ``builder``, or None when there are none. Sines are one
    Drake ``Sine``, steps a zero-order-hold ``TrajectorySource`` up to ``horizon_s``, noise a
    :class:`BandLimitedNoise`; several kinds are summed by an ``Adder``."""
    parts = []
    sines = [d for d in disturbances if d.kind == "sine"]
    if sines:
        wave = builder.AddNamedSystem("disturbance_sines", Sine(
            np.array([d.amplitude for d in sines], float), np.array([2 * np.pi * d.frequency_hz for d in sines]),
            np.array([d.phase_rad for d in sines], float), True))
        parts.append(_on_joints(builder, "disturbance_sines_to_joints", wave.get_output_port(0),
                                [d.joint for d in sines]))
    steps = sorted((d for d in disturbances if d.kind == "step"), key=lambda d: d.t_s)
    if steps:
        times = sorted({0.0, *(d.t_s for d in steps)})
        values = np.zeros((4, len(times)))
        for d in steps:
            values[d.joint - 1, [i for i, t in enumerate(times) if t >= d.t_s]] += d.amplitude
        end = max(horizon_s, times[-1]) + 1.0
        source = builder.AddNamedSystem("disturbance_steps", TrajectorySource(
            PiecewisePolynomial.ZeroOrderHold(times + [end], np.hstack([values, values[:, -1:]]))))
        parts.append(source.get_output_port())
    noises = [d for d in disturbances if d.kind == "noise"]
    if noises:
        noise = builder.AddSystem(BandLimitedNoise([d.std for d in noises], [d.bandwidth_hz for d in noises], seed,
                                                   Ts))
        parts.append(_on_joints(builder, "disturbance_noise_to_joints", noise.get_output_port(),
                                [d.joint for d in noises]))
    return sum_ports(builder, parts, "disturbance_sum")


def sum_ports(builder, ports, name: str):
    """One port carrying the sum of ``ports`` (an ``Adder`` for two or more), None for none."""
    if len(ports) <= 1:
        return ports[0] if ports else None
    adder = builder.AddNamedSystem(name, Adder(len(ports), 4))
    for i, port in enumerate(ports):
        builder.Connect(port, adder.get_input_port(i))
    return adder.get_output_port()


def add_coulomb_friction(builder, plant, coulomb, speed: float, state=None):
    """The generalized force -c_i sat(v_i / speed) from the SCARA's state (Drake's [q; v]; the
    output port ``state``, default the plant's): a linear ramp through v = 0 (continuous, so
    the error-controlled integrator needs no event at a reversal), the full c_i beyond
    ``speed``. Three C++ primitives; the output port, or None when every c_i is 0."""
    c = np.asarray(coulomb, float)
    if not np.any(c):
        return None
    pick = np.zeros((4, 8))
    pick[:, 4:] = np.eye(4) / float(speed)
    scaled = builder.AddNamedSystem("coulomb_speed", MatrixGain(pick))
    ramp = builder.AddNamedSystem("coulomb_ramp", Saturation(-np.ones(4), np.ones(4)))
    force = builder.AddNamedSystem("coulomb_force", MatrixGain(-np.diag(c)))
    builder.Connect(state if state is not None else plant.get_state_output_port(), scaled.get_input_port())
    builder.Connect(scaled.get_output_port(), ramp.get_input_port())
    builder.Connect(ramp.get_output_port(), force.get_input_port())
    return force.get_output_port()


def add_actuators(builder, effort_limit, faults, delay_s: float, Ts: float):
    """The actuator stage: (input port of the command, output port of the applied torque,
    the ActuatorLimiter or None). The command is clamped to the effort limits (lowered by
    ``torque-limit`` faults: an :class:`~scara_drake.sim.actuator.ActuatorLimiter`, which
    counts the clamped periods) and, with ``delay_s`` > 0, delayed by a ``DiscreteTimeDelay``
    sampling the held command (an exact delay of a signal that changes only at multiples of
    its period)."""
    limit = np.asarray(effort_limit, float)
    limiter = None
    if any(f.kind == "torque-limit" for f in faults):
        limiter = builder.AddSystem(ActuatorLimiter(limit, faults, Ts))
        command, clamped = limiter.GetInputPort("u_cmd"), limiter.GetOutputPort("u")
    else:
        clamp = builder.AddNamedSystem("effort_limits", Saturation(-limit, limit))
        command, clamped = clamp.get_input_port(), clamp.get_output_port()
    if delay_s <= 0:
        return command, clamped, limiter
    steps = delay_steps(delay_s, Ts)
    if steps is None:
        raise ConfigError(f"actuation_delay_s = {delay_s!r}: must be a multiple of Ts / 10 = {Ts / 10:g} s")
    period, n = steps
    # the delay line samples the command at the instants the controller changes it, and sees
    # the value before the change (Drake's simultaneous discrete updates): n - 1 steps of its
    # buffer delay the torque by n periods
    delay = builder.AddNamedSystem("actuation_delay", DiscreteTimeDelay(period, n - 1, 4))
    builder.Connect(clamped, delay.get_input_port())
    return command, delay.get_output_port(), limiter


class PayloadSchedule:
    """The true payload over time: ``payload(t)`` and :meth:`apply`, which writes the robot
    of time t into a plant context (``apply_parameters``: the tool's mass and inertia; so
    ``plant.CalcTotalMass(context)`` changes at each event). Drake's systems cannot change
    another system's parameters from inside a diagram, so whoever advances the simulator
    applies the events at their times (``ClosedLoop.advance_to``)."""

    def __init__(self, base_params, initial_kg: float, radius_m: float, events=()):
        self.base = base_params  # the true robot without its payload
        self.initial_kg, self.radius_m = float(initial_kg), float(radius_m)
        self.events = tuple((float(e.t_s), float(e.payload_kg)) for e in events)

    @property
    def times(self) -> tuple:
        return tuple(t for t, _ in self.events)

    def payload(self, t: float) -> float:
        kg = self.initial_kg
        for t_e, value in self.events:
            if t_e <= t + 1e-12:
                kg = value
        return kg

    def params_at(self, t: float):
        kg = self.payload(t)
        return self.base.with_payload(kg, self.radius_m) if (kg or self.radius_m) else self.base

    def apply(self, plant, plant_context, t: float) -> None:
        apply_parameters(plant, plant_context, self.params_at(t))
