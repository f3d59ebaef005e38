"""Named boxes of real variables and their unit-cube transforms."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Annotated

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from ctxcore.errors import SpecError

MAX_DIMS = 8


class Dim(BaseModel):
    """One named real dimension ``low <= x <= high``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z_][A-Za-z0-9_.\-]*$")]
    low: float
    high: float

    @field_validator("low", "high")
    @classmethod
    def _finite(cls, v: float) -> float:
        if not math.isfinite(v):
            raise ValueError("bound must be a finite number")
        return v

    @model_validator(mode="after")
    def _ordered(self) -> Dim:
        if not self.low < self.high:
            raise ValueError(f"low ({self.low}) must be < high ({self.high}) for {self.name!r}")
        return self


class Box:
    """An axis-aligned box of 1–8 named dimensions, with transforms to and from ``[0, 1]^d``.

    Example:
        >>> box = Box.from_bounds([(-2, 2), (0, 10)], names=["a", "b"])
        >>> box.to_unit([0.0, 5.0])
        array([0.5, 0.5])
    """

    def __init__(self, dims: Sequence[Dim]) -> None:
        dims = list(dims)
        if not 1 <= len(dims) <= MAX_DIMS:
            raise SpecError(f"a box needs 1 to {MAX_DIMS} dimensions, got {len(dims)}")
        seen: set[str] = set()
        for d in dims:
            if d.name in seen:
                raise SpecError(f"duplicate dimension name {d.name!r}")
            seen.add(d.name)
        self.dims: tuple[Dim, ...] = tuple(dims)
        self.low = np.array([d.low for d in dims], dtype=float)
        self.high = np.array([d.high for d in dims], dtype=float)
        self.width = self.high - self.low

    @classmethod
    def from_bounds(
        cls, bounds: Iterable[tuple[float, float]], names: Sequence[str] | None = None,
        prefix: str = "x",
    ) -> Box:
        """A box from ``[(low, high), ...]``; names default to ``x1, x2, ...``."""
        bounds = list(bounds)
        if names is None:
            names = [f"{prefix}{i + 1}" for i in range(len(bounds))]
        names = list(names)
        if len(names) != len(bounds):
            raise SpecError(f"{len(names)} names for {len(bounds)} bounds")
        try:
            return cls([Dim(name=n, low=lo, high=hi) for n, (lo, hi) in zip(names, bounds,
                                                                             strict=True)])
        except ValueError as exc:
            raise SpecError(str(exc)) from None

    @property
    def dim(self) -> int:
        return len(self.dims)

    @property
    def names(self) -> list[str]:
        return [d.name for d in self.dims]

    @property
    def bounds(self) -> np.ndarray:
        """A ``2 x d`` array ``[low; high]`` (BoTorch's bounds layout)."""
        return np.stack([self.low, self.high])

    def to_unit(self, x: np.ndarray | Sequence[float]) -> np.ndarray:
        """Map points of the box (``(..., d)``) to the unit cube."""
        return (np.asarray(x, dtype=float) - self.low) / self.width

    def from_unit(self, u: np.ndarray | Sequence[float]) -> np.ndarray:
        """Map points of the unit cube (``(..., d)``) to the box."""
        return self.low + np.asarray(u, dtype=float) * self.width

    def contains(self, x: np.ndarray | Sequence[float], tol: float = 1e-9) -> np.ndarray:
        """Whether each point (``(..., d)``) lies in the box, with a relative tolerance."""
        x = np.asarray(x, dtype=float)
        slack = tol * self.width
        return np.all((x >= self.low - slack) & (x <= self.high + slack), axis=-1)

    def corners(self) -> np.ndarray:
        """The ``2^dim`` vertices of the box, ``(2^dim, dim)`` in actual units."""
        bits = (np.arange(2 ** self.dim)[:, None] >> np.arange(self.dim)) & 1
        return self.low + bits * self.width

    def clip(self, x: np.ndarray | Sequence[float]) -> np.ndarray:
        """Clip points into the box."""
        return np.clip(np.asarray(x, dtype=float), self.low, self.high)

    def check_point(self, x: np.ndarray | Sequence[float], what: str = "point") -> np.ndarray:
        """Validate a single point's length and finiteness; returns it as a float array."""
        arr = np.asarray(x, dtype=float).reshape(-1)
        if arr.size != self.dim:
            raise SpecError(
                f"{what} has {arr.size} values, expected {self.dim} ({', '.join(self.names)})")
        if not np.all(np.isfinite(arr)):
            raise SpecError(f"{what} has non-finite values: {arr.tolist()}")
        return arr

    def to_list(self) -> list[dict[str, float | str]]:
        return [d.model_dump() for d in self.dims]

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Box) and self.dims == other.dims

    def __repr__(self) -> str:
        inner = ", ".join(f"{d.name}∈[{d.low:g}, {d.high:g}]" for d in self.dims)
        return f"Box({inner})"


class ContextDistribution:
    """Where the contexts occur when the policy runs: uniform over the box (the default), or
    each context normal with a given mean and standard deviation (actual units), independent,
    truncated to the box. It weighs what the study learns: ``ipv`` integrates GP_s's variance
    over it, ``random`` draws from it, ``regret`` takes its candidate contexts from it (the
    first Sobol contexts, ``grid`` and the log-det/trace argmax stay over the whole box).

    Points are made from uniform variates ``u ∈ [0, 1)^d`` by the inverse CDF of each
    dimension, so a scrambled Sobol set stays a low-discrepancy set of the distribution.
    """

    def __init__(self, box: Box, mean: Sequence[float] | None = None,
                 std: Sequence[float] | None = None) -> None:
        self.box = box
        self.uniform = mean is None
        if not self.uniform:
            # in unit-cube coordinates, where the truncation is [0, 1] in every dimension
            self._m = (np.asarray(mean, float) - box.low) / box.width
            self._s = np.asarray(std, float) / box.width

    def from_uniform(self, u: np.ndarray) -> np.ndarray:
        """Unit-cube points ``(n, d)`` distributed as the contexts, from uniform ``u``."""
        u = np.asarray(u, float)
        if self.uniform:
            return u
        from scipy.stats import truncnorm  # here: importing scipy.stats costs ~0.4 s a process

        a, b = -self._m / self._s, (1.0 - self._m) / self._s
        return np.clip(truncnorm.ppf(u, a, b, loc=self._m, scale=self._s), 0.0, 1.0)

    def sample(self, rng: np.random.Generator, n: int | None = None) -> np.ndarray:
        """Contexts in actual units: one ``(d,)`` (``n`` None) or ``(n, d)``."""
        u = rng.random(self.box.dim if n is None else (n, self.box.dim))
        return self.box.from_unit(self.from_uniform(u))
