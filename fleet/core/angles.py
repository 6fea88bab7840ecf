"""Angles folded into [−π, π): one function for arrays, one for a single float.

Both fold the same way; the scalar one exists because numpy costs about a microsecond a call
on one number, which adds up in a per-robot loop (an autopilot, a bridge's conversions).
"""

from __future__ import annotations

import math

import numpy as np

from fleet.core.arrays import Array

TWO_PI = 2.0 * math.pi


def wrap_angle(angle_rad: Array | float) -> Array:
    """Angles folded into [−π, π). (With floor rather than %, which numpy computes several times
    slower for floats.)"""
    angle = np.asarray(angle_rad, dtype=np.float64)
    return angle - TWO_PI * np.floor((angle + np.pi) / TWO_PI)


def wrap_pi(angle_rad: float) -> float:
    """One angle folded into [−π, π), in plain floats."""
    return (angle_rad + math.pi) % TWO_PI - math.pi
