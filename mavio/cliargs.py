"""argparse types shared by the project's command lines: bounded numbers, comma vectors and link
URLs. Each raises argparse.ArgumentTypeError, so argparse names the argument and exits 2."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

from mavio.endpoint import LinkError, parse_url
from mavio.px4 import PX4_LINK_RATES_HZ


def number(lo: float, hi: float, *, integer: bool = False,
           open_lo: bool = False, open_hi: bool = False) -> Callable[[str], float]:
    """A finite number in [lo, hi] (open at either end with open_lo/open_hi); an int if
    integer."""
    def parse(text: str) -> float:
        try:
            value: float = int(text) if integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected {'an integer' if integer else 'a number'}, got {text!r}") from None
        ok = (math.isfinite(value) and (lo < value if open_lo else lo <= value)
              and (value < hi if open_hi else value <= hi))
        if not ok:
            left, right = "(" if open_lo else "[", ")" if open_hi else "]"
            raise argparse.ArgumentTypeError(
                f"must be in {left}{lo:g}, {hi:g}{right}, got {text!r}")
        return value
    return parse


def speed(hi: float) -> Callable[[str], float]:
    """A speed factor in (0, hi], or ``max`` (math.inf: as fast as the machine goes)."""
    bounded = number(0.0, hi, open_lo=True)

    def parse(text: str) -> float:
        return math.inf if text.strip().lower() == "max" else bounded(text)
    return parse


def floats(n: int, what: str) -> Callable[[str], tuple[float, ...]]:
    """n finite comma-separated numbers, e.g. a wind vector 'E,N,U'."""
    def parse(text: str) -> tuple[float, ...]:
        try:
            values = tuple(float(p) for p in text.split(","))
        except ValueError:
            values = ()
        if len(values) != n or not all(math.isfinite(v) for v in values):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return values
    return parse


def link_url(text: str) -> str:
    """A mavio link URL (udpin/udpout/tcp/tcpin/serial)."""
    try:
        parse_url(text)
    except LinkError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def link_spec(text: str) -> tuple[str, str | None]:
    """``URL[=MODE]``: a link URL and, optionally, its streams' mode (onboard, normal, gcs)."""
    url, sep, mode = text.rpartition("=") if "=" in text else (text, "", "")
    if sep and mode not in PX4_LINK_RATES_HZ:
        raise argparse.ArgumentTypeError(
            f"link mode must be one of {', '.join(PX4_LINK_RATES_HZ)}, got {mode!r} in "
            f"{text!r}")
    return link_url(url), (mode if sep else None)
