"""Angles (standard library only)."""

from __future__ import annotations

import math


def wrap_pi(a: float) -> float:
    """Into (-pi, pi]."""
    a = math.remainder(a, 2 * math.pi)
    return math.pi if a == -math.pi else a
