"""Deterministic seeds derived from the study seed and a position in the study.

Every random choice of a study (Sobol starts, optimizer restarts, DKL initialization, simulation
seeds) takes its seed from :func:`derive`, never from a global generator or the clock, so two runs
of one spec ask the same points whether they ran in one go, across restarts, or on many workers.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from contextlib import contextmanager

import torch


def derive(seed: int, tag: str, *position: int) -> int:
    """A 31-bit seed for the random choice ``tag`` at ``position`` (outer, inner, run, ...).

    Example:
        >>> derive(0, "sim", 3) == derive(0, "sim", 3)
        True
    """
    text = f"{int(seed)}|{tag}|" + ",".join(str(int(p)) for p in position)
    digest = hashlib.blake2b(text.encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") & 0x7FFFFFFF


@contextmanager
def torch_seed(seed: int) -> Iterator[None]:
    """Run a block with torch's global generator seeded, restoring the previous state after.

    BoTorch draws its raw samples and fit restarts from torch's global generator; this pins them
    to a derived seed without leaking state to the caller.
    """
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        yield
