"""Argument checks shared by the device base classes (a clear ValueError that names the argument)."""

from __future__ import annotations

import math
from typing import Any


def finite(x: Any, name: str) -> float:
    """``x`` as a finite float, else a ValueError that names ``name`` and says what it got."""
    try:
        value = float(x)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {x!r}") from None
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {x!r}")
    return value
