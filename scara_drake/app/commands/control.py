"""``scara-drake control``: a scenario's controller against a robot's LCM driver, in real time."""

import sys

from scara_drake.app.commands.args import (
    add_controller_argument,
    add_scenario_argument,
    duration_float,
    lcm_url_text,
    log_every_int,
    number,
    rho_float,
    scenario_overrides,
    theta_float,
)

#: exit code of a run the driver cut short (it stopped, or went silent): the results are written
CUT_SHORT = 1


HELP = "run a controller against a robot's LCM driver (scara-drake driver) in real time"
DESCRIPTION = ("Run the scenario's filter, controller and reference against a robot behind an LCM driver "
               "(scara-drake driver, or a real one speaking docs/LCM.md): wait for its first status, start "
               "from the positions it measures, answer every status with a torque command, and write what "
               "simulate writes (result.npz, metrics.json, scenario.yaml, figures), with the link's timing "
               "in metrics.json. Ctrl-C stops it (the driver holds; the results are written; exit 130); a "
               "driver that stops or falls silent ends the run too (exit 1, results written).")


def add_arguments(p):
    p.add_argument("--lcm", type=lcm_url_text, default=None, metavar="URL",
                   help="LCM URL of the driver (default udpm://239.255.76.67:7667?ttl=0)")
    add_scenario_argument(p, "the controller, estimator and reference of this scenario (default: the defaults)")
    add_controller_argument(p, listed=True)
    p.add_argument("--reference", default=None, help="setpoint1..setpoint8, or a CSV file with header t,q1,q2,q3,q4")
    p.add_argument("--duration", type=duration_float, default=None,
                   help="seconds (default: the reference's duration, 10 s for the setpoints)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--wait", type=number(0.0, 3600.0, open_lo=True, name="wait", unit="s"), default=10.0,
                   help="seconds to wait for the driver's first status (default 10)")
    p.add_argument("--driver-timeout-ms", type=number(2.0, 10_000.0, name="driver-timeout-ms", unit="ms"),
                   default=40.0, help="stop when no status arrives for this long (default 40)")
    p.add_argument("--log-every", type=log_every_int, default=None, metavar="N",
                   help="keep every N-th sample in the results (default 1)")
    p.add_argument("--rho", type=rho_float, default=None, help="H-inf attenuation level rho")
    p.add_argument("--option", action="append", default=None, metavar="KEY=VALUE",
                   help="a controller option (repeatable), e.g. --option omega=12")
    p.add_argument("--kf-theta", type=theta_float, default=None, help="H-inf Kalman filter theta")
    p.add_argument("--figure-format", default="png", choices=("png", "svg", "pdf"),
                   help="format of the figures (default png)")


def print_timing(timing: dict) -> None:
    rtt, compute = timing["round_trip_ms"], timing["controller_compute_ms"]

    def row(label, s):
        if not s["count"]:
            return f"{label:<34} (none)"
        return f"{label:<34} median {s['median']:.3f}, p99 {s['p99']:.3f}, max {s['max']:.3f} ({s['count']})"

    print(row("round trip [ms] (driver's clock)", rtt))
    print(row("status -> command here [ms]", compute))
    fraction = timing["missed_fraction"]
    print(f"missed periods {timing['missed_periods']} of {timing['periods']}"
          + (f" ({100 * fraction:.3f} %)" if fraction is not None else "")
          + f"; driver hold events {timing['driver_hold_events']}, periods in hold {timing['hold_periods']}; "
          f"commands refused {timing['commands_refused']}; driver now: {timing['final_driver_state']}")


def run(args) -> int:
    from pathlib import Path

    from scara_drake.app.commands.simulate import FIGURES, print_metrics
    from scara_drake.base import interrupts
    from scara_drake.base.io import check_output_dir, check_output_file, results_folder
    from scara_drake.base.progress import Progress, is_terminal
    from scara_drake.sim.lcm_control import control
    from scara_drake.sim.lcm_interface import DEFAULT_URL
    from scara_drake.sim.scenario import Scenario, resolve_scenario
    from scara_drake.sim.simulate import SIMULATE_OUTPUTS

    out = check_output_dir(args.out)
    for name in ["result.npz", "metrics.json", "scenario.yaml"] + [f"{f}.{args.figure_format}" for f in FIGURES]:
        check_output_file(Path(out) / name)
    scenario = resolve_scenario(args.scenario) if args.scenario else Scenario()
    scenario = scenario.replace(**scenario_overrides(args, scenario)).validate()
    url = args.lcm or DEFAULT_URL
    meter = {}

    def progress(t, total):
        if "bar" not in meter:
            meter["bar"] = Progress(round(total, 6), desc="controlled", unit="s", lines=None)
        meter["bar"].set(round(t, 6))

    print(f"scara-drake control: waiting for the driver on {url} ...", flush=True)
    interrupted = False
    with results_folder(out, SIMULATE_OUTPUTS):  # the data and the figures replace the old run's whole
        try:
            result, metrics = control(scenario, lcm_url=url, out=out, wait_s=args.wait,
                                      driver_timeout_s=args.driver_timeout_ms * 1e-3, figures=False,
                                      progress=progress if is_terminal() else None,
                                      log=lambda text: print(text, file=sys.stderr, flush=True))
        except KeyboardInterrupt as err:
            interrupted = True
            interrupts.clear()  # handled here: reported below with the results (not again by the CLI)
            result, metrics = getattr(err, "control_result", (None, None))
        finally:
            if "bar" in meter:
                meter["bar"].close()
        if metrics is None:  # interrupted before the run started: nothing written, the old results kept
            raise KeyboardInterrupt
        timing = metrics["timing"]
        if result is not None and len(result.t) > 1:
            from scara_drake.sim.plots import plot_result

            plot_result(result, out, figure_format=args.figure_format)
    print(f"scara-drake control: {metrics['config']['controller']} on {metrics['config']['reference']} against "
          f"the driver on {url}: {timing['periods'] * scenario.Ts:.3f} s in {timing['wall_s']:.2f} s wall "
          f"({timing['stop_reason'].replace('_', ' ')})")
    if result is not None and len(result.t) > 1:
        print_metrics(metrics)
    print_timing(timing)
    print(f"wrote {out / 'result.npz'}, {out / 'metrics.json'}, {out / 'scenario.yaml'} and figures in {out}")
    if interrupted:
        print("scara-drake control: interrupted (Ctrl-C): the driver holds", file=sys.stderr)
        return 130
    if timing["stop_reason"] in ("driver_lost", "driver_stopped", "two_drivers"):
        why = {"driver_lost": "the driver fell silent", "driver_stopped": "the driver stopped",
               "two_drivers": "two drivers publish on this URL"}[timing["stop_reason"]]
        print(f"scara-drake control: {why} after {timing['periods'] * scenario.Ts:.3f} s of "
              f"{timing['duration_asked_s']:g} s asked", file=sys.stderr)
        return CUT_SHORT
    return 0
