"""Per-step timings as sparse log-spaced histograms (40 bins a decade, ≈ 6 % wide), so that
medians and 99th percentiles over every step of every run survive resuming and aggregate exactly
to bin resolution."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence

import numpy as np

#: The timers of a run: the policy query, the IRL step, the MPC step, the adaptive #2 argmax
#: per step (reuses included) and per actual solve.
TIMERS = ("policy", "irl", "mpc", "argmax", "argmax_solve")
_BINS_PER_DECADE = 40


def _bin(ms: float) -> int:
    return int(math.floor(_BINS_PER_DECADE * math.log10(max(ms, 1e-5))))


def histogram(values_ms: Iterable[float]) -> dict[int, int]:
    """Sparse log-spaced histogram ``{bin: count}`` of durations in milliseconds."""
    out: dict[int, int] = {}
    for v in values_ms:
        b = _bin(float(v))
        out[b] = out.get(b, 0) + 1
    return out


def histogram_quantiles(hist: Mapping[int, int], qs: Sequence[float]) -> list[float | None]:
    """Quantiles (ms, the geometric centre of the bin) of a histogram; ``None`` when empty."""
    total = sum(hist.values())
    if total == 0:
        return [None for _ in qs]
    keys = sorted(hist)
    cum = np.cumsum([hist[k] for k in keys])
    out: list[float | None] = []
    for q in qs:
        i = int(np.searchsorted(cum, q * total, side="left"))
        k = keys[min(i, len(keys) - 1)]
        out.append(float(10.0 ** ((k + 0.5) / _BINS_PER_DECADE)))
    return out
