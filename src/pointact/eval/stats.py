"""Success statistics: rates with Wilson score confidence intervals."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

__all__ = ["SuccessStats", "wilson_interval"]

#: two-sided 95% normal quantile
Z_95 = 1.959963984540054


def wilson_interval(successes: int, trials: int, z: float = Z_95) -> tuple[float, float]:
    """Wilson score interval ``(low, high)`` for a binomial proportion ``successes / trials``.

    Unlike the normal approximation it stays inside [0, 1] and is sensible at 0 or n successes
    (e.g. 20/20 gives (0.839, 1.0)). ``trials == 0`` gives the uninformative (0, 1).
    """
    if trials < 0 or successes < 0 or successes > trials:
        raise ValueError(f"need 0 <= successes <= trials, got successes={successes}, trials={trials}")
    if z <= 0:
        raise ValueError(f"z must be > 0, got {z}")
    if trials == 0:
        return 0.0, 1.0
    n = float(trials)
    p = successes / n
    z2 = z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2.0 * n)) / denom
    half = z * math.sqrt(p * (1.0 - p) / n + z2 / (4.0 * n * n)) / denom
    low, high = max(0.0, centre - half), min(1.0, centre + half)
    # exact endpoints at the boundaries (floating point may leave 1e-17 residue)
    if successes == 0:
        low = 0.0
    if successes == trials:
        high = 1.0
    return low, high


@dataclass
class SuccessStats:
    """Success of one task (or a whole suite): counts, rate and its 95% Wilson interval."""

    successes: int
    trials: int
    rate: float
    ci_low: float
    ci_high: float

    @classmethod
    def from_outcomes(cls, outcomes: list[bool]) -> SuccessStats:
        k, n = int(sum(bool(o) for o in outcomes)), len(outcomes)
        low, high = wilson_interval(k, n)
        return cls(successes=k, trials=n, rate=(k / n if n else 0.0), ci_low=low, ci_high=high)

    def to_dict(self) -> dict[str, float | int]:
        return asdict(self)
