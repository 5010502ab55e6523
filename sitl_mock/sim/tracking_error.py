"""Tracking error figures from the ground truth: the mean and largest absolute horizontal errors."""
from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass
class ErrorStats:
    """Absolute horizontal errors of the airborne samples."""

    n: int = 0
    sum_abs_x: float = 0.0
    sum_abs_y: float = 0.0
    max_abs_x: float = 0.0
    max_abs_y: float = 0.0

    def add(self, x: float, y: float) -> None:
        self.n += 1
        x, y = abs(float(x)), abs(float(y))
        self.sum_abs_x += x
        self.sum_abs_y += y
        self.max_abs_x = max(self.max_abs_x, x)
        self.max_abs_y = max(self.max_abs_y, y)

    @property
    def mae_x(self) -> float:
        return self.sum_abs_x / self.n if self.n else math.nan

    @property
    def mae_y(self) -> float:
        return self.sum_abs_y / self.n if self.n else math.nan
