"""Interactive teleoperation in Meshcat: sliders set the target, a controller tracks it live.

Three pieces, each usable alone:

* :class:`TeleopReference`, a LeafSystem with the output ports of
  :class:`~scara_drake.sim.reference_source.ReferenceSource` (``x_ref`` 8, ``a_ref``
  4, plus ``q_target`` 4). It samples a joint-space target (any callable) every Ts and
  smooths it with a critically damped second-order filter per joint,
  q'' = omega^2 (r - q) - 2 omega q', so that a slider jump becomes a reference with
  continuous position and velocity and a bounded acceleration (the controllers'
  feedforward needs both). The filter is discretized exactly (target held over each
  period), so its outputs at t_k are the exact derivatives of the reference the controller
  samples, and a step settles to 1 % in 6.6 / omega seconds without overshoot.
* :class:`SliderTarget`, the four Meshcat sliders read as that target: the joint setpoints,
  or the tool point x, y, z and yaw through the closed-form inverse kinematics of
  :mod:`scara_drake.robot.kinematics`.
* :class:`TeleopSession`, the live loop: the closed loop of
  :func:`~scara_drake.sim.closed_loop.build_closed_loop` with the teleop reference plugged in,
  paced at real time, a trail of the tool point, a marker at the target, and buttons that
  run each of the eight setpoint tests (exactly the diagram ``scara-drake simulate`` runs,
  from the test's own initial state) and then hand the robot back to the sliders.
  ``scara-drake meshcat`` and ``examples/teleop.py`` call :func:`run_teleop`.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from pydrake.geometry import Rgba, Sphere
from pydrake.math import RigidTransform

from scara_drake.base import interrupts
from scara_drake.base.errors import ConfigError, UnreachableError
from scara_drake.control import registry
from scara_drake.robot.kinematics import ELBOWS, ScaraKinematics
from scara_drake.robot.reference import setpoint_names
from scara_drake.sim.closed_loop import build_closed_loop
from scara_drake.sim.scenario import Scenario, packaged_scenarios
from scara_drake.sim.teleop_reference import TeleopReference, critically_damped_transition

__all__ = ["HOME_Q", "SLIDER_MODES", "SliderTarget", "TeleopReference", "TeleopReport", "TeleopSession",
           "critically_damped_transition", "run_teleop"]

#: the robot's pose when a session starts (elbow up, arm at mid-reach, quill mid-stroke)
HOME_Q = (0.0, 1.2, 0.10, 0.0)
SLIDER_MODES = ("cartesian", "joint")
JOINT_SLIDERS = ("theta1 shoulder [rad]", "theta2 elbow [rad]", "theta3 quill [m]", "theta4 wrist [rad]")
CARTESIAN_SLIDERS = ("tool x [m]", "tool y [m]", "tool z [m]", "tool yaw [rad]")
FLIP_BUTTON = "flip elbow"
CYCLE_TEST = "cycle"  # the packaged standard pick-and-place cycle (button "run cycle", key C)
QUIT_BUTTON = "quit"
TRAIL_PATH = "/teleop/trail"
TARGET_PATH = "/teleop/target"


class SliderTarget:
    """Four Meshcat sliders read as a joint-space target (callable: ``target() -> q (4)``).

    ``mode="joint"``: the sliders are theta1..theta4 over their joint limits.
    ``mode="cartesian"``: they are the tool point x, y, z [m] and yaw [rad]; the target is
    their inverse kinematics on the ``elbow`` branch, theta4 nearest its previous value.
    A pose out of reach keeps the last reachable target; :attr:`error` then says why (and
    is ``None`` again once the pose is reachable).
    """

    def __init__(self, meshcat, kinematics, q0=HOME_Q, mode: str = "cartesian", elbow: str | None = None,
                 step: float = 1e-3):
        if mode not in SLIDER_MODES:
            raise ConfigError(f"sliders = {mode!r}: choose one of {', '.join(SLIDER_MODES)}")
        q0 = np.asarray(q0, dtype=float).reshape(4)
        elbow = kinematics.elbow_of(q0) if elbow is None else elbow
        if elbow not in ELBOWS:
            raise ConfigError(f"elbow = {elbow!r}: choose one of {', '.join(ELBOWS)}")
        self.meshcat = meshcat
        self.kinematics = kinematics
        self.mode = mode
        self.elbow = elbow
        self.step = float(step)
        self.error: str | None = None
        self.names = CARTESIAN_SLIDERS if mode == "cartesian" else JOINT_SLIDERS
        k = kinematics
        if mode == "cartesian":
            r = k.l1 + k.l2
            (x0, y0), (z_lo, z_hi) = k.shoulder_xy, k.z_range
            ranges = [(x0 - r, x0 + r), (y0 - r, y0 + r), (z_lo, z_hi), (-np.pi, np.pi)]
        else:
            ranges = list(zip(k.q_lower, k.q_upper))
        values = self._values_of(q0)
        for name, (lo, hi), value in zip(self.names, ranges, values):
            meshcat.AddSlider(name, float(lo), float(hi), self.step, float(np.clip(value, lo, hi)))
        self._values = self.values()  # as rounded to the step: until one moves, the target is exactly q0
        self._q = q0.copy()

    def _values_of(self, q) -> np.ndarray:
        if self.mode == "joint":
            return np.asarray(q, dtype=float).copy()
        p, yaw = self.kinematics.forward(q)
        return np.array([p[0], p[1], p[2], (float(yaw) + np.pi) % (2 * np.pi) - np.pi])

    def values(self) -> np.ndarray:
        """The four slider values as the page shows them."""
        return np.array([self.meshcat.GetSliderValue(n) for n in self.names])

    def _solve(self, values) -> bool:
        try:
            self._q = self.kinematics.inverse(values[:3], values[3], elbow=self.elbow, q4_near=self._q[3])
        except UnreachableError as err:
            self.error = str(err)
            return False
        self.error = None
        return True

    def __call__(self) -> np.ndarray:
        values = self.values()
        if not np.array_equal(values, self._values):  # inverse kinematics only when a slider moved
            self._values = values
            if self.mode == "joint":
                self._q = values.copy()
            else:
                self._solve(values)
        return self._q.copy()

    def set_from_q(self, q) -> None:
        """Move the sliders to show configuration ``q`` (its elbow branch becomes the current
        one); until a slider moves, the target is exactly ``q``."""
        q = np.asarray(q, dtype=float).reshape(4)
        if self.mode == "cartesian":
            self.elbow = self.kinematics.elbow_of(q)
        for name, value in zip(self.names, self._values_of(q)):
            self.meshcat.SetSliderValue(name, float(value))
        self._values = self.values()
        self._q = q.copy()
        self.error = None

    def flip_elbow(self) -> None:
        """Switch to the other elbow branch (cartesian mode) and re-solve the current pose."""
        if self.mode != "cartesian":
            return
        self.elbow = "down" if self.elbow == "up" else "up"
        if not self._solve(self._values):
            self.elbow = "down" if self.elbow == "up" else "up"  # stay where the pose is reachable

    def delete(self) -> None:
        for name in self.names:
            self.meshcat.DeleteSlider(name)


@dataclass
class TeleopReport:
    """What a :meth:`TeleopSession.run` call did."""

    simulated_s: float
    wall_s: float
    stopped_by: str  # "duration", "quit button" or "Ctrl-C"
    tests: list = field(default_factory=list)
    q: np.ndarray | None = None  # final joint positions (paper order)
    tool: np.ndarray | None = None  # final tool point [m]
    target_tool: np.ndarray | None = None  # the tool point of the target [m]

    @property
    def realtime_factor(self) -> float | None:
        return self.simulated_s / self.wall_s if self.wall_s > 0 else None


class TeleopSession:
    """A live Meshcat session: sliders -> :class:`TeleopReference` -> the chosen controller.

    Builds the closed loop once (``build_closed_loop(reference_source=TeleopReference(...))``,
    no loggers), adds the sliders, the buttons ``run setpoint1`` .. ``run setpoint8`` (keys
    1..8), ``flip elbow`` (key E) and ``quit`` (key Q), and draws the tool point's trail
    and a marker at the target (red while the slider pose is out of reach). :meth:`run`
    advances in steps of ``ui_period`` simulated seconds, paced at ``realtime_rate``
    (0: as fast as possible), polling the buttons between steps.

    A ``run setpointN`` button runs that test exactly as ``scara-drake simulate`` does (its
    own diagram, started from the test's initial state, so the robot jumps there) for the
    test's duration (``test_duration`` to shorten it), then copies the robot, filter and
    controller state back into the teleop loop and moves the sliders to where the test's
    reference ended.
    """

    def __init__(self, meshcat, *, controller: str = "hinf", sliders: str = "cartesian",
                 elbow: str | None = None, Ts: float = 1e-3, omega: float = 4.0, noise_std: float = 0.0,
                 realtime_rate: float = 1.0, q0=HOME_Q, test_duration: float | None = None,
                 trail_points: int = 600, ui_period: float = 0.05, log=print):
        registry.get(controller)
        if not (np.isfinite(realtime_rate) and realtime_rate >= 0):
            raise ConfigError(f"realtime_rate = {realtime_rate!r}: must be finite and >= 0 (0 = as fast as possible)")
        if test_duration is not None and not test_duration > 0:
            raise ConfigError(f"test_duration = {test_duration!r}: must be > 0")
        self.meshcat = meshcat
        self.controller = controller
        self.Ts = float(Ts)
        self.noise_std = noise_std
        self.realtime_rate = float(realtime_rate)
        self.test_duration = test_duration
        self.ui_period = float(ui_period)
        self.log = log or (lambda *a, **k: None)
        self.kinematics = ScaraKinematics.from_urdf()
        q0 = np.asarray(q0, dtype=float).reshape(4)
        if not self.kinematics.within_limits(q0):
            raise ConfigError(f"q0 = {q0.tolist()}: outside the joint limits")
        self.target = SliderTarget(meshcat, self.kinematics, q0, mode=sliders, elbow=elbow)
        self.reference = TeleopReference(self.target, q0, Ts=self.Ts, omega=omega,
                                         q_lower=self.kinematics.q_lower, q_upper=self.kinematics.q_upper)
        self.scenario = Scenario(controller=controller, noise_std=noise_std, Ts=self.Ts).validate()
        self.loop = build_closed_loop(self.scenario.replace(initial_q=[float(v) for v in q0]),
                                      reference_source=self.reference, meshcat=meshcat, log=False)
        if hasattr(self.loop.controller, "check_feasible"):  # as simulate() does: fail early, with a message
            self.loop.controller.check_feasible(self.loop.x0)
        if self.loop.estimator is not None:
            self.loop.estimator.check_theta(self.loop.x0)
        self.simulator = self._simulator(self.loop)
        self.tests_available = setpoint_names() + [CYCLE_TEST]
        packaged = packaged_scenarios()
        self._test_scenarios = {name: packaged[name] for name in self.tests_available}
        self.test_buttons = {f"run {name}": name for name in self.tests_available}
        for i, button in enumerate(self.test_buttons, start=1):
            meshcat.AddButton(button, "KeyC" if button == f"run {CYCLE_TEST}" else f"Digit{i}" if i < 10 else "")
        meshcat.AddButton(FLIP_BUTTON, "KeyE")
        meshcat.AddButton(QUIT_BUTTON, "KeyQ")
        self._clicks = {b: 0 for b in (*self.test_buttons, FLIP_BUTTON, QUIT_BUTTON)}
        self._pending_test: str | None = None
        self.trail = deque(maxlen=int(trail_points))
        self._rgba_ok, self._rgba_bad = Rgba(0.85, 0.1, 0.6, 0.6), Rgba(1.0, 0.0, 0.0, 0.9)
        meshcat.SetObject(TARGET_PATH, Sphere(0.015), self._rgba_ok)
        self._target_ok = True
        meshcat.SetCameraPose(camera_in_world=[0.9, -1.0, 0.85], target_in_world=[0.2, 0.0, 0.3])
        self.time = 0.0  # simulated seconds in this session (teleop and tests)
        self.tests_run: list[str] = []
        self._last_error = None
        self._update_ui(self.loop, self.simulator.get_context(), self._marker_q())

    # ------------------------------------------------------------------ helpers
    def _simulator(self, loop):
        simulator = loop.create_simulator()
        simulator.set_target_realtime_rate(self.realtime_rate)
        return simulator

    def _new_clicks(self, button) -> int:
        count = self.meshcat.GetButtonClicks(button)
        new = count - self._clicks[button]
        self._clicks[button] = count
        return new

    def _poll_tests(self) -> str | None:
        for button, name in self.test_buttons.items():
            if self._new_clicks(button) > 0:
                self._pending_test = name
        pending, self._pending_test = self._pending_test, None
        return pending

    def _marker_q(self):
        """Where the target marker goes: None (the slider point itself) in cartesian mode."""
        return None if self.target.mode == "cartesian" else self._teleop_target_q()

    def _teleop_target_q(self):
        return self.reference.GetOutputPort("q_target").Eval(
            self.reference.GetMyContextFromRoot(self.simulator.get_context()))

    def _update_ui(self, loop, context, q_target) -> None:
        q = loop.plant.GetPositions(loop.plant.GetMyContextFromRoot(context), loop.station.scara_instance)
        p, _ = self.kinematics.forward(q)
        self.trail.append(p)
        if len(self.trail) > 1:
            self.meshcat.SetLine(TRAIL_PATH, np.array(self.trail).T, 2.0, Rgba(0.85, 0.1, 0.6, 1.0))
        p_target = self.kinematics.forward(q_target)[0] if q_target is not None else self.target.values()[:3]
        self.meshcat.SetTransform(TARGET_PATH, RigidTransform(p_target))
        ok = self.target.error is None
        if ok != self._target_ok:
            self.meshcat.SetObject(TARGET_PATH, Sphere(0.015), self._rgba_ok if ok else self._rgba_bad)
            self._target_ok = ok
        if self.target.error and self.target.error != self._last_error:
            self.log(f"out of reach, holding the last target: {self.target.error}")
        self._last_error = self.target.error

    def _steps(self, simulator, t_stop, budget_end):
        """Yield after each UI step until ``t_stop`` (simulator time) or the session budget."""
        while True:
            context = simulator.get_context()
            remaining = t_stop - context.get_time()
            if budget_end is not None:
                remaining = min(remaining, budget_end - self.time)
            if remaining <= 1e-9:
                return
            if self._new_clicks(QUIT_BUTTON) > 0:
                raise _Quit
            interrupts.check()  # a Ctrl-C lost in a C++ callback (interrupts.py)
            dt = min(self.ui_period, remaining)
            simulator.AdvanceTo(context.get_time() + dt)
            self.time += dt
            yield context

    # ------------------------------------------------------------------ the loop
    def run(self, duration: float | None = None) -> TeleopReport:
        """Run until ``duration`` simulated seconds have passed (None: until the ``quit``
        button or Ctrl-C). Ctrl-C ends the run cleanly: it returns a report."""
        if duration is not None and not (np.isfinite(duration) and duration > 0):
            raise ConfigError(f"duration = {duration!r}: must be > 0")
        budget_end = None if duration is None else self.time + duration
        start_time, start_wall, first_test = self.time, time.perf_counter(), len(self.tests_run)
        self.simulator.ResetStatistics()  # real-time pacing counts from now, not from construction
        stopped_by = "duration"
        try:
            while budget_end is None or self.time < budget_end - 1e-9:
                test = self._poll_tests()
                if test is not None:
                    self._run_test(test, budget_end)
                    continue
                if self._new_clicks(FLIP_BUTTON) > 0:
                    self.target.flip_elbow()
                    self.log(f"elbow {self.target.elbow}")
                t_stop = self.simulator.get_context().get_time() + self.ui_period
                for context in self._steps(self.simulator, t_stop, budget_end):
                    self._update_ui(self.loop, context, self._marker_q())
        except _Quit:
            stopped_by = "quit button"
        except KeyboardInterrupt:
            interrupts.clear()  # handled here: the session ends as its quit button would end it
            stopped_by = "Ctrl-C"
        return self._report(start_time, start_wall, first_test, stopped_by)

    def _run_test(self, name, budget_end) -> None:
        # the teleop loop's controller and filter design (a packaged test may name its own, as
        # the cycle's hinf at 50 rad/s): the hand-back copies the filter's state from the test's
        # loop into the teleop loop's
        scenario = self._test_scenarios[name].replace(controller=self.controller, noise_std=self.noise_std,
                                                      Ts=self.Ts, estimator=self.loop.scenario.estimator,
                                                      controller_options=self.loop.scenario.controller_options)
        loop = build_closed_loop(scenario, meshcat=self.meshcat, log=False)
        duration = self.test_duration or scenario.duration_s or loop.trajectory.duration or 10.0
        self.log(f"running {name} ({loop.trajectory.description}) for {duration:g} s")
        self.tests_run.append(name)
        simulator = self._simulator(loop)
        t_end = round(duration / self.Ts) * self.Ts
        source_context = loop.reference_source.GetMyContextFromRoot(simulator.get_context())
        self.trail.clear()  # the test starts from its own initial state
        self._update_ui(loop, simulator.get_context(), loop.trajectory.evaluate(0.0)[0])
        try:
            for context in self._steps(simulator, t_end, budget_end):
                q_ref = loop.reference_source.GetOutputPort("x_ref").Eval(source_context)[:4]
                self._update_ui(loop, context, q_ref)
                self._pending_test = self._poll_tests()
                if self._pending_test is not None:  # another test was asked for: stop this one
                    break
        finally:
            self._hand_back(loop, simulator.get_context())

    def _hand_back(self, loop, source) -> None:
        """Copy the robot, the filter and the controller from a test's context into the
        teleop loop, with the reference resting where the test's reference is now."""
        target = self.simulator.get_mutable_context()
        plant_src = loop.plant.GetMyContextFromRoot(source)
        self.loop.plant.SetPositionsAndVelocities(self.loop.plant.GetMyMutableContextFromRoot(target),
                                                  loop.plant.GetPositionsAndVelocities(plant_src))
        for mine, theirs in ((self.loop.estimator, loop.estimator), (self.loop.controller, loop.controller)):
            if mine is None:
                continue
            mine.GetMyMutableContextFromRoot(target).get_mutable_discrete_state().SetFrom(
                theirs.GetMyContextFromRoot(source).get_discrete_state())
        q_ref, qd_ref, _ = loop.trajectory.evaluate(source.get_time())
        q_ref = self.reference.clip(q_ref)
        self.reference.reset(target, q_ref, qd_ref, target=q_ref)
        self.target.set_from_q(q_ref)
        self.simulator.Initialize()  # the state changed between AdvanceTo calls; re-anchors real time

    def _report(self, start_time, start_wall, first_test, stopped_by) -> TeleopReport:
        context = self.simulator.get_context()
        plant = self.loop.plant
        q = plant.GetPositions(plant.GetMyContextFromRoot(context), self.loop.station.scara_instance)
        return TeleopReport(simulated_s=self.time - start_time, wall_s=time.perf_counter() - start_wall,
                            stopped_by=stopped_by, tests=self.tests_run[first_test:], q=q,
                            tool=self.kinematics.forward(q)[0],
                            target_tool=self.kinematics.forward(self._teleop_target_q())[0])

    def close(self) -> None:
        """Remove the sliders, buttons, trail and marker (the robot stays on the page)."""
        self.meshcat.DeleteAddedControls()
        self.meshcat.Delete("/teleop")


class _Quit(Exception):
    """The page's quit button was pressed."""


def run_teleop(meshcat, *, duration: float | None = None, log=print, **options) -> TeleopReport:
    """Run a :class:`TeleopSession` (``options`` are its keyword arguments) until
    ``duration`` simulated seconds, the quit button or Ctrl-C; then remove the controls."""
    session = TeleopSession(meshcat, log=log, **options)
    try:
        return session.run(duration)
    finally:
        session.close()
