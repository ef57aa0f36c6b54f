"""The value types of the ``swarm-sim`` commands' arguments (argparse ``type=``) and of their
mission-file overrides: each rejects bad input with a message that names it."""

from __future__ import annotations

import argparse
import math

from pheromone.tback import ADAPTIVE
from protocol.errors import ConfigError


def t_back(text: str) -> float | str:
    if text in (*ADAPTIVE, "inf"):  # pheromone.tback: evolve_one, evolve_swarm, stale_t_back
        return math.inf if text == "inf" else text
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"t_back={text!r}: not a number, 'inf', 'dynamic', 'swarm' or 'stale'") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"t_back={text!r}: must be positive")
    return value


def int_list(text: str) -> list[int]:
    try:
        values = [int(x) for x in text.split(",") if x]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected whole numbers separated by commas") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected positive whole numbers")
    return values


def t_back_list(text: str) -> list[float]:
    values = [t_back(x) for x in text.split(",") if x]
    if not values or any(isinstance(v, str) for v in values):
        raise argparse.ArgumentTypeError(f"{text!r}: expected numbers or inf (dynamic has its own flag)")
    return values  # type: ignore[return-value]


def positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: not a whole number") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: must be a positive whole number")
    return v


def positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: not a number") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"{text!r}: must be a positive number")
    return v


def parse_xy(name: str, text: str) -> tuple[float, float]:
    """``X,Y`` in local metres; raises :class:`ConfigError` naming ``name``."""
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(f"{name}={text!r}: expected X,Y in metres") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise ConfigError(f"{name}={text!r}: expected X,Y in metres")
    return x, y
