"""Argument checks shared by the modules of the on-policy learner (and the networks).

Each raises ``ValueError`` naming the argument, the value it got and what it accepts.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["is_number", "check_float", "check_int", "check_choice"]


def is_number(x) -> bool:
    """A real number, not a bool."""
    return not isinstance(x, bool) and isinstance(x, (int, float, np.integer, np.floating))


def check_float(name: str, value, lo: float | None = None, hi: float | None = None, *,
                 lo_open: bool = False, hi_open: bool = False) -> float:
    """``value`` as a finite float in ``[lo, hi]`` (an end excluded when ``*_open``)."""
    if not is_number(value) or not math.isfinite(float(value)):
        raise ValueError(f"{name} must be a finite number; got {value!r}")
    v = float(value)
    if lo is not None and (v < lo or (lo_open and v == lo)):
        raise ValueError(f"{name} must be {'>' if lo_open else '>='} {lo}; got {value!r}")
    if hi is not None and (v > hi or (hi_open and v == hi)):
        raise ValueError(f"{name} must be {'<' if hi_open else '<='} {hi}; got {value!r}")
    return v


def check_int(name: str, value, minimum: int = 1) -> int:
    """``value`` as an int (not a bool) of at least ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}; got {value!r}")
    return int(value)


def check_choice(name: str, value, choices: tuple[str, ...]) -> str:
    """``value``, which must be one of ``choices``."""
    if value not in choices:
        raise ValueError(f"{name} must be one of {list(choices)}; got {value!r}")
    return value
