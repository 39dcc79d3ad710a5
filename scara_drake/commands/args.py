"""Argument types shared by the commands: each rejects a bad value with a message that
names the value and the rule (argparse then exits with code 2); and the mapping of the
shared flags onto scenario fields (:func:`scenario_overrides`)."""

import argparse
import math

from scara_drake.errors import ScenarioError


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"{value} must be > 0")
    return value


def seed_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 0:  # the upper bound is the scenario's (Scenario.validate)
        raise argparse.ArgumentTypeError(f"{value}: a seed must be an integer >= 0")
    return value


def _finite_float(text: str, allow_zero: bool) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    ok = value >= 0 if allow_zero else value > 0  # False for NaN too
    if not ok or not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{value} must be finite and {'>=' if allow_zero else '>'} 0")
    return value


def nonnegative_float(text: str) -> float:
    return _finite_float(text, allow_zero=True)


def positive_float(text: str) -> float:
    return _finite_float(text, allow_zero=False)


def _option_value(text: str):
    """A ``--option`` value: a bool, an int, a float, a comma-separated list of floats or a string."""
    lowered = text.strip().lower()
    if lowered in ("true", "false"):
        return lowered == "true"
    for kind in (int, float):
        try:
            value = kind(text)
        except ValueError:
            continue
        if isinstance(value, float) and not math.isfinite(value):
            raise ScenarioError(f"--option value {text!r}: must be finite")
        return value
    if "," in text:
        try:
            values = [float(v) for v in text.split(",")]
        except ValueError:
            return text
        if not all(map(math.isfinite, values)):
            raise ScenarioError(f"--option value {text!r}: must be finite")
        return values
    return text


def scenario_overrides(args, scenario) -> dict:
    """The scenario fields the command's flags change (only flags that were given).

    ``--m2-change F`` multiplies the scenario's m2 by (1 + F); ``--fault`` appends to its
    faults; ``--rho``, ``--r`` and ``--option KEY=VALUE`` update its controller options
    (the controller refuses options it does not have)."""
    given = lambda name: getattr(args, name, None) is not None  # noqa: E731
    out = {}
    for flag, name in (("controller", "controller"), ("reference", "reference"), ("duration", "duration_s"),
                       ("seed", "seed"), ("noise", "noise_std"), ("ts", "Ts")):
        if given(flag):
            out[name] = getattr(args, flag)
    if given("fault"):
        out["faults"] = list(scenario.faults) + list(args.fault)
    robot = {}
    if given("urdf"):
        robot["urdf"] = args.urdf
    if given("payload"):
        robot["payload_kg"] = args.payload
    if given("m2_change"):
        if not (math.isfinite(args.m2_change) and args.m2_change > -1.0):
            raise ScenarioError(f"--m2-change {args.m2_change}: the real m2 must stay > 0 (a fraction > -1)")
        scale = dict(scenario.robot.scale)
        scale["m2"] = scale.get("m2", 1.0) * (1.0 + args.m2_change)
        robot["scale"] = scale
    if robot:
        out["robot"] = scenario.robot.replace(**robot)
    options = dict(scenario.controller_options)
    if given("rho"):
        options["rho"] = args.rho
    if given("r"):
        options["R"] = args.r
    for item in getattr(args, "option", None) or ():
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ScenarioError(f"--option {item!r}: write KEY=VALUE")
        options[key.strip()] = _option_value(value)
    if options != scenario.controller_options:
        out["controller_options"] = options
    if given("kf_theta"):
        out["estimator"] = scenario.estimator.replace(theta=args.kf_theta)
    return out
