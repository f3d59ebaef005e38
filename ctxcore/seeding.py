"""Deterministic seeds derived from the study seed and a position in the study.

Every random choice of a study (Sobol starts, optimizer restarts, DKL initialization, simulation
seeds) takes its seed from :func:`derive`, never from a global generator or the clock, so two runs
of one spec ask the same points whether they ran in one go, across restarts, or on many workers.
"""

from __future__ import annotations

import hashlib
import math
import threading
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np


def derive(seed: int, tag: str, *position: int) -> int:
    """A 31-bit seed for the random choice ``tag`` at ``position`` (outer, inner, run, ...).

    Example:
        >>> derive(0, "sim", 3) == derive(0, "sim", 3)
        True
    """
    text = f"{int(seed)}|{tag}|" + ",".join(str(int(p)) for p in position)
    digest = hashlib.blake2b(text.encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") & 0x7FFFFFFF


#: One GP thread per process. torch's default dtype, its intra-op thread count and its global
#: generator are process-wide, and the model code sets all three (``float64()``, ``exact()``,
#: :func:`torch_seed`); two threads doing model work at once would change each other's dtype
#: and draws, hence their requests. Every model block holds this re-entrant lock (the driver's
#: ``ask``/``tell``/``restore`` hold it for a whole step), so any caller — the orchestrator's
#: runners, a REST handler rebuilding a surrogate, user code with threads — is serialized here.
#: Simulations never take it.
TORCH_STATE_LOCK = threading.RLock()


@contextmanager
def torch_seed(seed: int) -> Iterator[None]:
    """Run a block with torch's global generator seeded, restoring the previous state after.

    BoTorch draws its raw samples and fit restarts from torch's global generator; this pins them
    to a derived seed without leaking state to the caller. (torch is imported here, not at the
    top: simulation workers derive seeds and never load torch.)
    """
    import torch

    with TORCH_STATE_LOCK, torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        yield


def sobol(dim: int, n: int, seed: int) -> np.ndarray:
    """The first ``n`` points ``(n, dim)`` of a scrambled Sobol sequence in ``[0, 1)^dim``.

    Computed in float64 with numpy (SciPy), independent of torch's default dtype: torch's
    ``SobolEngine`` rounds its first point in the default dtype, so a process running at
    float32 asked different points than one at float64.
    """
    if n <= 0:
        return np.zeros((0, dim))
    from scipy.stats import qmc  # here: importing scipy.stats costs ~0.4 s a process

    engine = qmc.Sobol(dim, scramble=True, rng=np.random.default_rng(seed))
    return engine.random_base2(max(0, math.ceil(math.log2(n))))[:n]
