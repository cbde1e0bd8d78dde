"""Argument checks shared by the configs, envs, planners and modules, with one message format.

Every check raises before any work starts, with a message that names the parameter, the allowed
range and the value given: ``<key> must be <allowed>, got <value>.`` The allowed sets that
several layers check (planning modes, mean-field weightings) are defined here once.

Examples:
    >>> from torchrl_ctfde.validation import check_choice, check_int
    >>> check_int("n_uavs", 6), check_choice("mode", "ctfde", MODES)
    (6, 'ctfde')
    >>> check_int("n_uavs", 0)
    Traceback (most recent call last):
    ...
    ValueError: n_uavs must be an integer >= 1, got 0.
"""
from __future__ import annotations

import math

__all__ = ["MODES", "WEIGHTINGS", "check_choice", "check_int", "check_number", "require"]

#: Planning modes of the env: ``ctpde`` (a central planner knows every UAV) or ``ctfde`` (each UAV
#: plans from the neighbours it senses).
MODES = ("ctpde", "ctfde")
#: Weightings of the CTFDE mean field: the paper's inverse distance, or the uniform mean of Yang et al.
WEIGHTINGS = ("inverse_distance", "uniform")


def require(cond: bool, key: str, allowed: str, value) -> None:
    """Raises ``ValueError("<key> must be <allowed>, got <value>.")`` unless ``cond``."""
    if not cond:
        raise ValueError(f"{key} must be {allowed}, got {value!r}.")


def check_choice(key: str, value, choices):
    """``value`` if it is one of ``choices``, else a ``ValueError`` naming ``key`` and the choices."""
    require(value in choices, key, f"one of {tuple(choices)}", value)
    return value


def check_int(key: str, value, minimum: int = 1) -> int:
    """``value`` as an ``int`` if it is an integer ``>= minimum`` (an integral float passes).

    A value that is not an integer raises ``TypeError``, one below ``minimum`` ``ValueError``;
    both name ``key``.
    """
    integral = isinstance(value, int) or (isinstance(value, float) and value.is_integer())
    if isinstance(value, bool) or not integral:
        raise TypeError(f"{key} must be an integer >= {minimum}, got {value!r}.")
    require(value >= minimum, key, f"an integer >= {minimum}", value)
    return int(value)


def check_number(key: str, value, low: float = -math.inf, high: float = math.inf, *,
                 low_open: bool = False, high_open: bool = False) -> float:
    """``value`` as a ``float`` if it is a finite number in the interval ``low .. high``.

    ``low_open`` / ``high_open`` exclude the bound (``(0, 1]``: ``low=0, high=1, low_open=True``).
    """
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    ok = ok and (value > low if low_open else value >= low) and (value < high if high_open else value <= high)
    if math.isinf(high):
        allowed = f"{'>' if low_open else '>='} {low:g}"
    elif math.isinf(low):
        allowed = f"{'<' if high_open else '<='} {high:g}"
    else:
        allowed = f"in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
    require(ok, key, allowed, value)
    return float(value)
