"""The LCM link in real time: a driver and a controller as two processes (issue #26's targets).

Run: .venv/bin/python benchmarks/lcm_link.py [--scenario setpoint3] [--duration 10] [--runs 1]
     [--chrt PRIORITY] [--pin]

Per run: ``scara-drake driver`` on a fresh multicast port, ``scara-drake control`` for the
duration, then a second controller killed (SIGKILL) one second into its run, to time the
watchdog; a listener in this process stamps every status and command. Then the same scenario
simulated in one process, for the tracking comparison (the worst second-half position RMSE).
Printed: the CPU, the load average and a Python speed index (the best of 5 of
``sum(range(1000))``: the machine's state while it ran), and one table row per run. With
``--chrt P`` both processes run under SCHED_FIFO priority P (``chrt -f P``; root, or
CAP_SYS_NICE), as a real-time deployment would; ``--pin`` puts the driver on CPU 0 and the
controllers on CPU 1 (``taskset``). Numbers measured with it are in the README,
"Run against a robot driver".
"""

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
import timeit
from pathlib import Path

import numpy as np

ENV = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
_CTRL_C = ("import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
           "from scara_drake.app.cli import main; sys.exit(main())")


def cpu_model() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
        return next(line.split(":", 1)[1].strip() for line in out.splitlines() if line.startswith("Model name"))
    except (OSError, StopIteration):
        return "unknown"


def speed_index_us() -> float:
    return min(timeit.repeat("sum(range(1000))", number=2000, repeat=5)) / 2000 * 1e6


class Listener(threading.Thread):
    def __init__(self, url):
        from pydrake.lcm import DrakeLcm

        from scara_drake.sim.lcm_interface import COMMAND_CHANNEL, STATUS_CHANNEL, decode_command, decode_status

        super().__init__(daemon=True)
        self.lcm = DrakeLcm(url)
        self.statuses, self.commands, self.stop = [], [], False
        self.lcm.Subscribe(STATUS_CHANNEL, lambda d: self.statuses.append((time.monotonic(), decode_status(d))))
        self.lcm.Subscribe(COMMAND_CHANNEL, lambda d: self.commands.append((time.monotonic(), decode_command(d))))
        self.start()

    def run(self):
        while not self.stop:
            self.lcm.HandleSubscriptions(10)


def start(prefix, *args):
    return subprocess.Popen(prefix + [sys.executable, "-c", _CTRL_C, *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=ENV)


def wait_until(predicate, timeout):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return False


def worst_second_half(metrics) -> float:
    return max(metrics["rmse_second_half"][k] for k in ("x1", "x3", "x5", "x7"))


def one_run(scenario, duration, prefix, folder, pin=False):
    from scara_drake.sim.lcm_interface import HOLD, WATCHDOG, H

    url = f"udpm://239.255.76.67:{random.randint(20_000, 60_000)}?ttl=0"
    listener = Listener(url)
    driver = start(prefix + (["taskset", "-c", "0"] if pin else []), "driver", "--scenario", scenario, "--lcm", url,
                   "--quiet")
    prefix = prefix + (["taskset", "-c", "1"] if pin else [])
    try:
        if not wait_until(lambda: listener.statuses, 300):
            raise RuntimeError("the driver sent no status")
        out = Path(folder) / "control"
        done = subprocess.run(prefix + [sys.executable, "-m", "scara_drake", "control", "--scenario", scenario,
                                        "--lcm", url, "--duration", str(duration), "--out", str(out)],
                              capture_output=True, text=True, env=ENV, timeout=3600)
        if done.returncode != 0:
            print(done.stderr[-2000:], file=sys.stderr)
        metrics = json.loads((out / "metrics.json").read_text())
        # the watchdog: a controller killed mid-run
        killed = start(prefix, "control", "--scenario", scenario, "--lcm", url, "--duration", "60", "--out",
                       Path(folder) / "killed", "--driver-timeout-ms", "5000")
        begun = len(listener.statuses)
        wait_until(lambda: len(listener.statuses) > begun and not int(listener.statuses[-1][1][H["state"]]) & HOLD,
                   300)
        time.sleep(1.0)
        killed.kill()
        killed.wait()
        n_commands = len(listener.commands)
        wait_until(lambda: int(listener.statuses[-1][1][H["state"]]) & WATCHDOG, 10)
        time.sleep(0.05)
    finally:
        if driver.poll() is None:
            driver.send_signal(signal.SIGINT)
        driver_out, _ = driver.communicate(timeout=60)
        listener.stop = True
    print("driver: " + " / ".join(line for line in driver_out.strip().splitlines()[-2:]), flush=True)
    last_t, last = listener.commands[n_commands - 1]
    hold_t, hold = next((t, s) for t, s in listener.statuses if int(s[H["state"]]) & WATCHDOG and t >= last_t)
    return metrics, (hold_t - last_t) * 1e3, (hold[H["utime"]] - hold[H["answered_utime"]]) * 1e-3


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="setpoint3")
    parser.add_argument("--duration", type=float, default=10.0)
    parser.add_argument("--runs", type=int, default=1)
    parser.add_argument("--chrt", type=int, default=None, metavar="PRIORITY")
    parser.add_argument("--pin", action="store_true", help="the driver on CPU 0, the controllers on CPU 1 (taskset)")
    args = parser.parse_args()
    prefix = ["chrt", "-f", str(args.chrt)] if args.chrt else []
    print(f"CPU: {cpu_model()}, {os.cpu_count()} cores; load average {os.getloadavg()[0]:.2f}; "
          f"speed index {speed_index_us():.1f} us (sum(range(1000)); lower is faster)"
          + (f"; both processes under chrt -f {args.chrt}" if prefix else "")
          + ("; the driver on CPU 0, the controller on CPU 1" if args.pin else ""), flush=True)
    from scara_drake.sim.simulate import simulate

    reference = simulate(args.scenario, duration_s=args.duration).metrics()
    one = worst_second_half(reference)
    print(f"one process: worst 2nd-half position RMSE {one:.3e}", flush=True)
    print("| run | RTT median / p99 / max [ms] | controller status->command median / p99 / max [ms] | missed periods "
          "| driver holds | refused | watchdog hold after the last command: wall / driver clock [ms] "
          "| worst 2nd-half RMSE (x one process) | load |")
    print("|---|---|---|---|---|---|---|---|---|")
    for run in range(1, args.runs + 1):
        with tempfile.TemporaryDirectory() as folder:
            metrics, wall_ms, clock_ms = one_run(args.scenario, args.duration, prefix, folder, args.pin)
        t = metrics["timing"]
        rtt, c = t["round_trip_ms"], t["controller_compute_ms"]
        rmse = worst_second_half(metrics) if metrics.get("rmse_second_half") else float("nan")
        print(f"| {run} | {rtt['median']:.3f} / {rtt['p99']:.3f} / {rtt['max']:.3f} "
              f"| {c['median']:.3f} / {c['p99']:.3f} / {c['max']:.3f} "
              f"| {t['missed_periods']} of {t['periods']} ({100 * (t['missed_fraction'] or 0):.3f} %) "
              f"| {t['driver_hold_events']} | {t['commands_refused']} | {wall_ms:.1f} / {clock_ms:.0f} "
              f"| {rmse:.3e} (x{rmse / one:.2f}) | {os.getloadavg()[0]:.2f} |", flush=True)


if __name__ == "__main__":
    np.set_printoptions(precision=4)
    main()
