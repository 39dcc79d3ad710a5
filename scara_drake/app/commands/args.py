"""Argument types shared by the commands: each rejects a bad value with a message that
names the value and the rule (argparse then exits with code 2); and the mapping of the
shared flags onto scenario fields (:func:`scenario_overrides`)."""

import argparse

from scara_drake.base import numbers
from scara_drake.base.errors import ConfigError, ScenarioError
from scara_drake.base.numbers import check_number, parse_number

#: the ranges of the flags that map to no scenario field (those that do use the scenario's
#: bounds, from scara_drake.base.numbers); sweeps: runs of one study and local worker processes
MAX_RUNS = 10_000
MAX_JOBS = 256
#: rho beyond ~1e5 makes scipy's Riccati weight numerically singular (docs/DEVELOPERS.md)
MAX_RHO = 1e5
R_RANGE = (1e-6, 1e6)
MAX_THETA = 1e6


def number(lo=None, hi=None, *, integer: bool = False, open_lo: bool = False, name: str | None = None,
           unit: str = "", why: str = ""):
    """An argparse ``type``: the number written, finite and within [lo, hi] (``open_lo``:
    (lo, hi]); argparse prints the refusal as ``argument --flag: 'TEXT': RULE``, exit 2."""

    def convert(text: str):
        try:
            return parse_number(text, None, lo, hi, integer=integer, open_lo=open_lo, unit=unit, why=why)
        except ConfigError as err:
            raise argparse.ArgumentTypeError(str(err)) from None

    convert.__name__ = name or ("integer" if integer else "number")  # argparse names the type on errors
    return convert


positive_int = number(1, MAX_RUNS * 100, integer=True, name="positive_int")
seed_int = number(0, numbers.MAX_SEED, integer=True, name="seed")
log_every_int = number(1, numbers.MAX_LOG_EVERY, integer=True, name="log-every")
cycles_int = number(1, numbers.MAX_CYCLES, integer=True, name="cycles")
runs_int = number(1, MAX_RUNS, integer=True, name="runs")
jobs_int = number(1, MAX_JOBS, integer=True, name="jobs")
duration_float = number(0.0, numbers.MAX_DURATION_S, open_lo=True, name="duration", unit="s")
noise_float = number(0.0, 1.0, name="noise", unit="rad or m")
payload_float = number(0.0, numbers.MAX_PAYLOAD_KG, name="payload", unit="kg")
m2_change_float = number(-1.0, numbers.MAX_SCALE - 1.0, open_lo=True, name="m2_change",
                         why=f"the real m2 must stay > 0 and within {numbers.MAX_SCALE:g} x the scenario's")
ts_float = number(*numbers.TS_RANGE, name="ts", unit="s")
rho_float = number(0.0, MAX_RHO, open_lo=True, name="rho",
                   why="beyond 1e5 the Riccati weight is numerically singular")
r_float = number(*R_RANGE, name="r")
theta_float = number(0.0, MAX_THETA, name="theta")


def scale_item(text: str) -> tuple[str, float]:
    """An argparse ``type`` for ``--scale KEY=FACTOR``: (a key of robot.scale, a factor > 0 and
    <= MAX_SCALE); argparse prints the refusal naming the key and the rule, exit 2."""
    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or not key or not value.strip():
        raise argparse.ArgumentTypeError(f"{text!r}: write KEY=FACTOR, e.g. m2=1.6 (the real m2 is 1.6 x the "
                                         "URDF's)")
    if key not in numbers.SCALE_KEYS:
        raise argparse.ArgumentTypeError(f"{text!r}: unknown parameter {key!r}; scale one of "
                                         f"{', '.join(numbers.SCALE_KEYS)} (geometry and gravity are the URDF's)")
    try:
        factor = parse_number(value, None, 0.0, numbers.MAX_SCALE, open_lo=True, why="a factor on the URDF's value")
    except ConfigError as err:
        raise argparse.ArgumentTypeError(f"{key}: {err}") from None
    return key, factor


scale_item.__name__ = "scale"  # argparse names the type on errors


def add_controller_argument(p, default=None, help="registry name (default hinf)", listed: bool = False) -> None:
    """``--controller``, one of the registry's names; ``listed``: the help's epilog lists them,
    each with its line."""
    from scara_drake.control import registry  # here: --help of another command needs no controller

    p.add_argument("--controller", default=default, choices=registry.names(), help=help)
    if listed:
        p.epilog = "controllers:\n" + registry.describe()
        p.formatter_class = argparse.RawDescriptionHelpFormatter


def add_scenario_argument(p, help: str) -> None:
    """``--scenario NAME|FILE.yaml[:NAME]``: a packaged scenario or one of a YAML file."""
    p.add_argument("--scenario", type=name_text, default=None, metavar="NAME|FILE.yaml[:NAME]", help=help)


def add_scale_arguments(p) -> None:
    """``--scale KEY=FACTOR`` (repeatable) and its shorthand ``--m2-change F`` (= ``--scale
    m2=1+F``), beside a command's ``--payload``."""
    p.add_argument("--scale", type=scale_item, action="append", default=None, metavar="KEY=FACTOR",
                   help="the real robot's parameter KEY = FACTOR x the URDF's, the model stays nominal "
                        f"(repeatable; KEY: {', '.join(numbers.SCALE_KEYS)}; FACTOR in (0, {numbers.MAX_SCALE:g}]), "
                        "e.g. --scale m2=1.6 --scale b3=1.5")
    p.add_argument("--m2-change", type=m2_change_float, default=None, metavar="F",
                   help="shorthand for --scale m2=1+F (0.6: the real m2 60 %% heavier)")


def name_text(text: str) -> str:
    """An argparse ``type`` for a file, folder or address: not empty (an empty value would
    silently mean the default)."""
    if not text.strip():
        raise argparse.ArgumentTypeError(f"{text!r}: give a name (omit the flag for the default)")
    return text


def lcm_url_text(text: str) -> str:
    """An argparse ``type`` for ``--lcm``: an LCM URL the link can use (``lcmtypes.check_lcm_url``)."""
    from scara_drake.sim.lcmtypes import check_lcm_url

    try:
        return check_lcm_url(text, what="")
    except ConfigError as err:
        raise argparse.ArgumentTypeError(str(err).lstrip()) from None


def nonnegative_float(text: str) -> float:
    """A number >= 0 (and <= 1e12: no quantity of a run is larger)."""
    return number(0.0, numbers.MAX_MAGNITUDE)(text)


def positive_float(text: str) -> float:
    """A number > 0 (and <= 1e12)."""
    return number(0.0, numbers.MAX_MAGNITUDE, open_lo=True)(text)


def _option_value(text: str, key: str):
    """A ``--option`` value: a bool, an int, a float, a comma-separated list of numbers or a
    string; numbers are finite and within +-1e12 (:mod:`scara_drake.base.numbers`)."""
    stripped = text.strip()
    if stripped.lower() in ("true", "false"):
        return stripped.lower() == "true"
    what = f"--option {key}"
    limit = int(numbers.MAX_MAGNITUDE)
    try:
        value = int(stripped)
    except ValueError:
        pass
    else:
        return check_number(value, what, -limit, limit, integer=True, error=ScenarioError, written=repr(text))
    try:
        float(stripped)
    except ValueError:
        pass
    else:
        return parse_number(text, what, error=ScenarioError)
    if "," in text:
        try:
            [float(v) for v in text.split(",")]
        except ValueError:
            return text
        return [parse_number(v, f"{what} entry", error=ScenarioError) for v in text.split(",")]
    return text


def scenario_overrides(args, scenario) -> dict:
    """The scenario fields the command's flags change (only flags that were given).

    ``--scale KEY=FACTOR`` sets ``robot.scale.KEY`` (the other factors of the scenario stay);
    ``--m2-change F`` is its shorthand ``--scale m2=1+F``; ``--fault`` appends to its faults;
    ``--rho``, ``--r`` and ``--option KEY=VALUE`` update its controller options (the
    controller refuses options it does not have). The scenario's controller options are its
    controller's: a ``--controller`` other than the scenario's starts from that controller's
    defaults (the cycle's ``bandwidth: 50`` of hinf is not an option of computed torque)."""
    given = lambda name: getattr(args, name, None) is not None  # noqa: E731
    out = {}
    for flag, name in (("controller", "controller"), ("reference", "reference"), ("duration", "duration_s"),
                       ("seed", "seed"), ("noise", "noise_std"), ("ts", "Ts"), ("log_every", "log_every")):
        if given(flag):
            out[name] = getattr(args, flag)
    if given("fault"):
        out["faults"] = list(scenario.faults) + list(args.fault)
    robot = {}
    if given("urdf"):
        robot["urdf"] = args.urdf
    if given("payload"):
        robot["payload_kg"] = args.payload
    scale = dict(scenario.robot.scale)
    for key, factor in getattr(args, "scale", None) or ():
        scale[key] = check_number(factor, f"--scale {key}", 0.0, numbers.MAX_SCALE, open_lo=True, error=ScenarioError)
    if given("m2_change"):
        check_number(args.m2_change, "--m2-change", -1.0, numbers.MAX_SCALE - 1.0, open_lo=True, error=ScenarioError,
                     why="the real m2 must stay > 0")
        if any(key == "m2" for key, _ in getattr(args, "scale", None) or ()):
            raise ScenarioError("--m2-change F is --scale m2=1+F: give one of them")
        scale["m2"] = 1.0 + args.m2_change
    if scale != scenario.robot.scale:
        robot["scale"] = scale
    if robot:
        out["robot"] = scenario.robot.replace(**robot)
    other = given("controller") and args.controller != scenario.controller
    options = {} if other else dict(scenario.controller_options)
    if given("rho"):
        options["rho"] = args.rho
    if given("r"):
        options["R"] = args.r
    for item in getattr(args, "option", None) or ():
        key, sep, value = item.partition("=")
        if not sep or not key.strip() or not value.strip():
            raise ScenarioError(f"--option {item!r}: write KEY=VALUE (a key and a value)")
        options[key.strip()] = _option_value(value, key.strip())
    if options != scenario.controller_options:
        out["controller_options"] = options
    if given("kf_theta"):
        out["estimator"] = scenario.estimator.replace(theta=args.kf_theta)
    return out
