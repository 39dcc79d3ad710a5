"""``scara-drake driver``: the simulated robot as its own process, behind an LCM driver."""

import argparse

from scara_drake.app.commands.args import (
    add_scale_arguments,
    add_scenario_argument,
    lcm_url_text,
    name_text,
    noise_float,
    number,
    payload_float,
    scenario_overrides,
    seed_int,
)

#: the status rates a driver offers [Hz] (its period a whole number of microseconds)
RATE_RANGE = (10.0, 10_000.0)
WATCHDOG_MS_RANGE = (1.0, 10_000.0)


def rate_hz(text: str) -> float:
    value = number(*RATE_RANGE, name="rate-hz", unit="Hz")(text)
    period_us = 1e6 / value
    if abs(period_us - round(period_us)) > 1e-6 * period_us:
        raise argparse.ArgumentTypeError(f"{text!r}: the period 1e6 / rate = {period_us:g} us must be a whole "
                                         "number of microseconds (e.g. 1000, 500, 250 Hz)")
    return value


HELP = "the simulated robot behind an LCM driver, in real time (for scara-drake control)"
DESCRIPTION = ("Simulate the scenario's robot (the station: plant, joint stops, sensor, payload, faults, "
               "disturbances) in real time as its own process, behind an LCM driver: it publishes "
               "lcmt_scara_status on SCARA_STATUS at --rate-hz and applies the lcmt_scara_command of "
               "SCARA_COMMAND that answer them. Without a fresh command for --watchdog-ms it holds (zero "
               "torque plus damping, the quill braked); commands of the wrong size, not finite or beyond "
               "the effort limits are refused and counted. Until its first command the robot is braked and "
               "its clock stands at 0. Ctrl-C or SIGTERM stop it after a last status saying so. "
               "docs/LCM.md documents the messages.")


def add_arguments(p):
    add_scenario_argument(p, "the robot of this scenario (a packaged one or a YAML file; default: the defaults)")
    p.add_argument("--lcm", type=lcm_url_text, default=None, metavar="URL",
                   help="LCM URL (default udpm://239.255.76.67:7667?ttl=0: this machine only)")
    p.add_argument("--rate-hz", type=rate_hz, default=None,
                   help="status rate = the robot's sampling rate (default 1 / the scenario's Ts: 1000)")
    p.add_argument("--watchdog-ms", type=number(*WATCHDOG_MS_RANGE, name="watchdog-ms", unit="ms"), default=10.0,
                   help="hold when the last valid command answers a status this old (default 10)")
    p.add_argument("--duration", type=number(0.0, 7 * 24 * 3600.0, open_lo=True, name="duration", unit="s"),
                   default=None, help="stop after this many seconds (default: run until Ctrl-C)")
    p.add_argument("--noise", type=noise_float, default=None, help="position measurement noise std [rad, m]")
    p.add_argument("--seed", type=seed_int, default=None, help="measurement noise seed")
    p.add_argument("--payload", type=payload_float, default=None, help="payload on the tool [kg]")
    add_scale_arguments(p)
    p.add_argument("--fault", action="append", default=None, metavar="SPEC",
                   help="inject a fault (repeatable; see scara-drake simulate --help), timed from the first command")
    p.add_argument("--urdf", type=name_text, default=None, help="robot URDF (default: the packaged one)")
    p.add_argument("--quiet", action="store_true", help="print only the summary at the end")


def run(args) -> int:
    from scara_drake.sim.driver import Driver
    from scara_drake.sim.lcm_interface import COMMAND_CHANNEL, DEFAULT_URL, STATUS_CHANNEL
    from scara_drake.sim.scenario import Scenario, resolve_scenario

    scenario = resolve_scenario(args.scenario) if args.scenario else Scenario()
    scenario = scenario.replace(**scenario_overrides(args, scenario))
    if args.rate_hz is not None:
        scenario = scenario.replace(Ts=1.0 / args.rate_hz)
    scenario = scenario.validate()
    url = args.lcm or DEFAULT_URL
    driver = Driver(scenario, lcm_url=url, watchdog_s=args.watchdog_ms * 1e-3,
                    horizon_s=args.duration if args.duration is not None else None)
    name = args.scenario or "default"
    print(f"scara-drake driver: the {name} robot on {url}: {STATUS_CHANNEL} at {1.0 / scenario.Ts:g} Hz, "
          f"{COMMAND_CHANNEL} in, watchdog {args.watchdog_ms:g} ms; braked, waiting for a controller "
          f"(Ctrl-C stops)", flush=True)
    log = None if args.quiet else (lambda text: print(text, flush=True))
    report = driver.run(args.duration, log=log)
    rtt, step = report.round_trip_ms, report.step_ms
    how = {"interrupted": "stopped (Ctrl-C)", "duration": "stopped (--duration)"}.get(report.stopped_by,
                                                                                    report.stopped_by)
    print(f"{how} after {report.periods} periods ({report.periods * scenario.Ts:.3f} s), "
          f"{report.commanded_periods} integrated; missed {report.missed_periods}, holds {report.hold_events}, "
          f"commands {report.commands_received} received, {report.commands_refused} refused; "
          f"overruns {report.overruns}", flush=True)
    if rtt["count"]:
        print(f"round trip [ms]: median {rtt['median']:.2f}, p99 {rtt['p99']:.2f}, max {rtt['max']:.2f} "
              f"({rtt['count']} commands); driver step [ms]: median {step['median']:.2f}, "
              f"p99 {step['p99']:.2f}, max {step['max']:.2f}", flush=True)
    return 0
