"""Argument types shared by the commands: each rejects a bad value with a message that
names the value and the rule (argparse then exits with code 2)."""

import argparse


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"{value} must be > 0")
    return value


def _finite_float(text: str, allow_zero: bool) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    ok = value >= 0 if allow_zero else value > 0  # False for NaN too
    if not ok or value == float("inf"):
        raise argparse.ArgumentTypeError(f"{value} must be finite and {'>=' if allow_zero else '>'} 0")
    return value


def nonnegative_float(text: str) -> float:
    return _finite_float(text, allow_zero=True)


def positive_float(text: str) -> float:
    return _finite_float(text, allow_zero=False)
