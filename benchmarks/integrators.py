"""Plant integration: accuracy and speed of the candidate integrators on the closed loop.

Run: .venv/bin/python benchmarks/integrators.py [--duration 10] [--references setpoint5,setpoint6]
     [--controller hinf]
For every reference (default: the eight setpoint tests) the reference solution is Drake's
error-controlled RK5 at accuracy 1e-12; every candidate is the same scenario with another
``simulator_config`` (or a discrete plant). Printed per candidate: the largest position and
velocity errors over the references, the largest position difference from the fixed-step RK3
at Ts/2 (the default before 0.3), and the summed wall time. Measured numbers and the choice
are in docs/DEVELOPERS.md ("Integration").
"""

import argparse
import time

import numpy as np
from pydrake.systems.analysis import SimulatorConfig


def fixed(scheme, h):
    return SimulatorConfig(integration_scheme=scheme, max_step_size=h, use_error_control=False,
                           publish_every_time_step=False)


def controlled(accuracy, h):
    return SimulatorConfig(integration_scheme="runge_kutta3", accuracy=accuracy, max_step_size=h,
                           use_error_control=True, publish_every_time_step=False)


PREVIOUS = "runge_kutta3, fixed h = Ts/2 (before 0.3)"
CANDIDATES = [
    ("runge_kutta3, error-controlled 1e-6, h <= 1.5 ms (the default)",
     dict(simulator_config=controlled(1e-6, 1.5e-3))),
    ("runge_kutta3, error-controlled 1e-7, h <= 1.5 ms", dict(simulator_config=controlled(1e-7, 1.5e-3))),
    ("runge_kutta3, error-controlled 1e-6, h <= Ts", dict(simulator_config=controlled(1e-6, 1e-3))),
    ("runge_kutta2, fixed h = Ts/2", dict(simulator_config=fixed("runge_kutta2", 5e-4))),
    (PREVIOUS, dict(simulator_config=fixed("runge_kutta3", 5e-4))),
    ("runge_kutta3, fixed h = Ts", dict(simulator_config=fixed("runge_kutta3", 1e-3))),
    ("bogacki_shampine3, fixed h = Ts", dict(simulator_config=fixed("bogacki_shampine3", 1e-3))),
    ("runge_kutta5, fixed h = Ts", dict(simulator_config=fixed("runge_kutta5", 1e-3))),
    ("discrete plant, time_step = Ts (SAP)", dict(plant_time_step=1e-3)),
]


def run(scenario):
    from scara_drake.sim.closed_loop import build_closed_loop

    loop = build_closed_loop(scenario)
    sim = loop.create_simulator()
    t0 = time.perf_counter()
    sim.AdvanceTo(scenario.duration_s)
    wall = time.perf_counter() - t0
    x = loop.loggers["x"].FindLog(sim.get_context()).data().T
    return x, wall


def main():
    from scara_drake.base.threads import pin_blas_threads
    from scara_drake.robot.reference import setpoint_names
    from scara_drake.sim.scenario import Scenario

    pin_blas_threads()
    parser = argparse.ArgumentParser()
    parser.add_argument("--duration", type=float, default=10.0)
    parser.add_argument("--references", default=",".join(setpoint_names()))
    parser.add_argument("--controller", default="hinf")
    args = parser.parse_args()
    worst = {name: [0.0, 0.0, 0.0, 0.0] for name, _ in CANDIDATES}  # q err, v err, q - previous, wall
    for reference in args.references.split(","):
        base = Scenario(reference=reference, controller=args.controller, duration_s=args.duration)
        ref, _ = run(base.replace(simulator_config=SimulatorConfig(
            integration_scheme="runge_kutta5", accuracy=1e-12, max_step_size=1e-3)))
        runs = {name: run(base.replace(**changes)) for name, changes in CANDIDATES}
        previous = runs[PREVIOUS][0]
        for name, (x, wall) in runs.items():
            n = min(len(x), len(ref), len(previous))
            err, diff = np.abs(x[:n] - ref[:n]), np.abs(x[:n] - previous[:n])
            w = worst[name]
            w[0], w[1] = max(w[0], err[:, 0::2].max()), max(w[1], err[:, 1::2].max())
            w[2], w[3] = max(w[2], diff[:, 0::2].max()), w[3] + wall
        print(f"done: {reference}", flush=True)
    print(f"reference: runge_kutta5, error-controlled, accuracy 1e-12; {args.controller}, "
          f"{args.references}, {args.duration:g} s each")
    print(f"{'integrator':<64}{'max |q err|':>13}{'max |v err|':>13}{'|q - previous|':>16}{'wall [s]':>10}")
    for name, (q_err, v_err, diff, wall) in worst.items():
        print(f"{name:<64}{q_err:>13.2e}{v_err:>13.2e}{diff:>16.2e}{wall:>10.2f}")


if __name__ == "__main__":
    main()
