"""Plant integration: accuracy and speed of the candidate integrators on the closed loop.

Run: .venv/bin/python benchmarks/integrators.py [--duration 3]
The reference solution is Drake's error-controlled RK5 at accuracy 1e-12.
Measured numbers and the choice are in docs/DEVELOPERS.md ("Integration").
"""

import argparse
import time

import numpy as np

CANDIDATES = [
    ("runge_kutta3 (default, error-controlled, accuracy 1e-6)", dict(integrator="runge_kutta3")),
    ("runge_kutta2:fixed h = Ts/2", dict(integrator="runge_kutta2:fixed")),
    ("runge_kutta3:fixed h = Ts/2 (chosen)", dict(integrator="runge_kutta3:fixed")),
    ("runge_kutta3:fixed h = Ts", dict(integrator="runge_kutta3:fixed", integrator_step=1e-3)),
    ("discrete plant, time_step = Ts (SAP)", dict(plant_time_step=1e-3)),
]


def run(duration, reference, **kw):
    from scara_drake.closed_loop import build_closed_loop

    loop = build_closed_loop(reference=reference, **kw)
    sim = loop.create_simulator()
    t0 = time.perf_counter()
    sim.AdvanceTo(duration)
    wall = time.perf_counter() - t0
    x = loop.loggers["x"].FindLog(sim.get_context()).data().T
    return x, wall


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--duration", type=float, default=3.0)
    parser.add_argument("--reference", default="setpoint6")
    args = parser.parse_args()
    ref, ref_wall = run(args.duration, args.reference, integrator="runge_kutta5",
                        integrator_step=1e-3, integrator_accuracy=1e-12)
    print(f"reference: runge_kutta5, error-controlled ({ref_wall:.2f} s wall)")
    print(f"{'integrator':<58}{'max |q err|':>14}{'max |v err|':>14}{'wall [s]':>10}")
    for name, kw in CANDIDATES:
        x, wall = run(args.duration, args.reference, **kw)
        n = min(len(x), len(ref))
        err = np.abs(x[:n] - ref[:n])
        print(f"{name:<58}{err[:, :4].max():>14.2e}{err[:, 4:].max():>14.2e}{wall:>10.2f}")


if __name__ == "__main__":
    main()
