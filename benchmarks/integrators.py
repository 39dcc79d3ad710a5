"""Plant integration: accuracy and speed of the candidate integrators on the closed loop.

Run: .venv/bin/python benchmarks/integrators.py [--duration 3] [--reference setpoint6] [--controller hinf]
The reference solution is Drake's error-controlled RK5 at accuracy 1e-12; every candidate is
the same scenario with another ``simulator_config`` (or a discrete plant). Measured numbers
and the choice are in docs/DEVELOPERS.md ("Integration").
"""

import argparse
import time

import numpy as np
from pydrake.systems.analysis import SimulatorConfig


def fixed(scheme, h):
    return SimulatorConfig(integration_scheme=scheme, max_step_size=h, use_error_control=False,
                           publish_every_time_step=False)


CANDIDATES = [
    ("runge_kutta3, error-controlled, accuracy 1e-6",
     dict(simulator_config=SimulatorConfig(integration_scheme="runge_kutta3", accuracy=1e-6, max_step_size=1e-3))),
    ("runge_kutta2 fixed h = Ts/2", dict(simulator_config=fixed("runge_kutta2", 5e-4))),
    ("runge_kutta3 fixed h = Ts/2 (the default)", dict(simulator_config=fixed("runge_kutta3", 5e-4))),
    ("runge_kutta3 fixed h = Ts", dict(simulator_config=fixed("runge_kutta3", 1e-3))),
    ("bogacki_shampine3 fixed h = Ts", dict(simulator_config=fixed("bogacki_shampine3", 1e-3))),
    ("runge_kutta5 fixed h = Ts", dict(simulator_config=fixed("runge_kutta5", 1e-3))),
    ("discrete plant, time_step = Ts (SAP)", dict(plant_time_step=1e-3)),
]


def run(scenario):
    from scara_drake.closed_loop import build_closed_loop

    loop = build_closed_loop(scenario)
    sim = loop.create_simulator()
    t0 = time.perf_counter()
    sim.AdvanceTo(scenario.duration_s)
    wall = time.perf_counter() - t0
    x = loop.loggers["x"].FindLog(sim.get_context()).data().T
    return x, wall


def main():
    from scara_drake.scenario import Scenario

    parser = argparse.ArgumentParser()
    parser.add_argument("--duration", type=float, default=3.0)
    parser.add_argument("--reference", default="setpoint6")
    parser.add_argument("--controller", default="hinf")
    args = parser.parse_args()
    base = Scenario(reference=args.reference, controller=args.controller, duration_s=args.duration)
    ref, ref_wall = run(base.replace(simulator_config=SimulatorConfig(
        integration_scheme="runge_kutta5", accuracy=1e-12, max_step_size=1e-3)))
    print(f"reference: runge_kutta5, error-controlled, accuracy 1e-12 ({ref_wall:.2f} s wall)")
    print(f"{'integrator':<50}{'max |q err|':>14}{'max |v err|':>14}{'wall [s]':>10}")
    for name, changes in CANDIDATES:
        x, wall = run(base.replace(**changes))
        n = min(len(x), len(ref))
        err = np.abs(x[:n] - ref[:n])
        print(f"{name:<50}{err[:, 0::2].max():>14.2e}{err[:, 1::2].max():>14.2e}{wall:>10.2f}")


if __name__ == "__main__":
    main()
