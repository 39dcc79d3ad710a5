"""``scara-drake simulate``: one closed-loop run of a scenario."""

import sys

from scara_drake.app.commands.args import (
    add_controller_argument,
    add_scale_arguments,
    add_scenario_argument,
    duration_float,
    log_every_int,
    name_text,
    noise_float,
    payload_float,
    r_float,
    rho_float,
    scenario_overrides,
    seed_int,
    theta_float,
    ts_float,
)

HELP = "run one closed-loop simulation and write its results"
DESCRIPTION = ("Run one scenario (a packaged one, a YAML file, or the defaults) and write result.npz, "
               "metrics.json, scenario.yaml and figures. Every other flag overrides one scenario field.")


def add_arguments(p):
    add_scenario_argument(p, "a packaged scenario (scara-drake scenarios) or a YAML file (default: the defaults)")
    p.add_argument("--out", required=True, help="output directory")
    add_controller_argument(p, listed=True)
    p.add_argument("--reference", default=None,
                   help="setpoint1..setpoint8, or a CSV file with header t,q1,q2,q3,q4")
    p.add_argument("--duration", type=duration_float, default=None,
                   help="seconds (default: the reference's duration, 10 s for the setpoints)")
    p.add_argument("--seed", type=seed_int, default=None, help="measurement noise seed (default 0)")
    p.add_argument("--log-every", type=log_every_int, default=None, metavar="N",
                   help="keep every N-th sample in the results (default 1; 10 for a 1 h run in ~90 MB)")
    p.add_argument("--noise", type=noise_float, default=None,
                   help="position measurement noise std [rad, m] (default 1e-5)")
    p.add_argument("--payload", type=payload_float, default=None,
                   help="payload on the tool [kg] that the controller's model does not know")
    add_scale_arguments(p)
    p.add_argument("--ts", type=ts_float, default=None, help="sampling period [s] (default 1e-3)")
    p.add_argument("--fault", action="append", default=None, metavar="SPEC",
                   help="inject a fault, e.g. sensor-nan:joint=2:t=3.0, dropout:t=2..2.5, "
                        "torque-limit:joint=1:value=5 (repeatable; see scara_drake/sim/faults.py)")
    p.add_argument("--urdf", type=name_text, default=None, help="robot URDF (default: the packaged one)")
    p.add_argument("--rho", type=rho_float, default=None, help="H-inf attenuation level rho")
    p.add_argument("--r", type=r_float, default=None,
                   help="H-inf scalar input weight r (R = r I, the paper's form; default: the per-joint R)")
    p.add_argument("--option", action="append", default=None, metavar="KEY=VALUE",
                   help="a controller option (repeatable), e.g. --option omega=12")
    p.add_argument("--kf-theta", type=theta_float, default=None, help="H-inf Kalman filter theta")
    p.add_argument("--meshcat", action="store_true",
                   help="visualize in Meshcat and write a self-contained replay.html")
    p.add_argument("--meshcat-host", default="localhost",
                   help="interface Meshcat listens on (default localhost; others warn)")
    p.add_argument("--figure-format", default="png", choices=("png", "svg", "pdf"),
                   help="format of the figures (default png)")


def print_metrics(metrics: dict) -> None:
    names = list(metrics["rmse"])
    print(f"{'':<24}" + "".join(f"{n:>11}" for n in names))
    for key, label in (("rmse", "tracking RMSE"), ("rmse_second_half", "RMSE, 2nd half"),
                       ("estimation_rmse", "estimation RMSE"), ("convergence_time_s", "convergence [s]")):
        print(f"{label:<24}" + "".join(f"{metrics[key][n]:>11.3e}" if metrics[key][n] is not None
                                       else f"{'unsettled':>11}" for n in names))
    inputs = list(metrics["energy_share_percent"])
    print(f"{'':<24}" + "".join(f"{n:>11}" for n in inputs))
    print(f"{'energy share [%]':<24}" + "".join(f"{metrics['energy_share_percent'][n]:>11.2f}" for n in inputs))
    print(f"{'max |u|':<24}" + "".join(f"{metrics['max_abs_u'][n]:>11.3f}" for n in inputs))
    events = {k: v for k, v in metrics["counters"].items() if not k.endswith("updates") or "saturated" in k}
    print("events: " + ", ".join(f"{k} = {v}" for k, v in events.items()))
    # no verdict on the run's eq. (100) ratio: over the whole run 2 V(t0) decides its sign, over
    # the second half it divides two noise floors (issue #23); `scara-drake attenuation` checks
    # the claim where it can fail (metrics.json keeps the ratio's terms)
    if metrics.get("degraded"):
        print("warning: this run degraded: " + "; ".join(metrics["degraded_reasons"]), file=sys.stderr)


#: the files simulate writes into --out (figures in the chosen format)
FIGURES = ("states_x1_x3_x5_x7", "states_x2_x4_x6_x8", "inputs", "errors", "lyapunov")


def run(args) -> int:
    from pathlib import Path

    from scara_drake.base.io import check_output_dir, check_output_file, results_folder
    from scara_drake.base.progress import Progress, is_terminal
    from scara_drake.sim.plots import plot_result
    from scara_drake.sim.scenario import Scenario, resolve_scenario
    from scara_drake.sim.simulate import SIMULATE_OUTPUTS, simulate

    # every output is checked before the run (nothing is created until the inputs are good)
    out = check_output_dir(args.out)
    names = ["result.npz", "metrics.json", "scenario.yaml"] + [f"{f}.{args.figure_format}" for f in FIGURES]
    for name in names + (["replay.html"] if args.meshcat else []):
        check_output_file(Path(out) / name)
    scenario = resolve_scenario(args.scenario) if args.scenario else Scenario()
    scenario = scenario.replace(**scenario_overrides(args, scenario)).validate()
    meshcat = None
    if args.meshcat:
        from scara_drake.app.meshcat_utils import replay_written, session_url, start_meshcat

        meshcat = start_meshcat(host=args.meshcat_host)
        print(f"Meshcat: {session_url(meshcat)}")

    meter = {}

    def progress(t, total):  # a tqdm bar with an ETA on a terminal; nothing in a log
        if "bar" not in meter:
            meter["bar"] = Progress(round(total, 6), desc="simulated", unit="s", lines=None)
        meter["bar"].set(round(t, 6))

    with results_folder(out, SIMULATE_OUTPUTS):  # the data and the figures replace the old run's whole
        try:
            result = simulate(scenario, meshcat=meshcat, out=out, figures=False,
                              progress=progress if is_terminal() else None)
        finally:
            if "bar" in meter:
                meter["bar"].close()
        plot_result(result, out, figure_format=args.figure_format)
    metrics = result.metrics()
    print(f"scara-drake simulate: {result.config['controller']} on {result.config['reference']}, "
          f"{result.config['duration_s']:g} s simulated in {result.wall_time_s:.2f} s wall "
          f"({metrics['realtime_factor']:.2f}x real time)")
    print_metrics(metrics)
    print(f"wrote {out / 'result.npz'}, {out / 'metrics.json'}, {out / 'scenario.yaml'} and figures in {out}")
    if meshcat is not None:
        replay_written(meshcat, out)
    return 0
