"""Parameters of the CAV–HDV intersection objective: every row of DESIGN.md §3 (paper §IV)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator


class CavParams(BaseModel):
    """The scenario, the MPC of eq. (14) and the metric eq. (15); defaults are the paper's."""

    model_config = ConfigDict(extra="forbid")

    dt: float = Field(0.2, gt=0, description="sampling time ΔT (s), eq. (6)")
    horizon: int = Field(20, ge=1, le=200, description="MPC horizon H (steps)")
    v_min: float = Field(0.0, description="CAV speed lower bound (m/s), eq. (7)")
    v_max: float = Field(0.5, description="CAV speed upper bound (m/s), eq. (7)")
    u_min: float = Field(-1.0, description="input lower bound of both cars (m/s²), eq. (7)")
    u_max: float = Field(0.8, description="input upper bound of both cars (m/s²), eq. (7)")
    r: float = Field(0.2, gt=0, description="safety radius (m), eq. (8)")
    eps: float = Field(1e-6, gt=0, description="ε inside the log of eq. (11)")
    p0_low: float = Field(-2.0, description="initial position lower bound (m)")
    p0_high: float = Field(-1.5, description="initial position upper bound (m)")
    v0_low: float = Field(0.2, ge=0, description="initial speed lower bound (m/s)")
    v0_high: float = Field(0.5, ge=0, description="initial speed upper bound (m/s)")
    exit_position: float = Field(1.0, description="the run ends when the CAV passes it (m)")
    max_steps: int = Field(200, ge=1, description="step cap of a run (200 × 0.2 s = 40 s)")
    v_ref: float = Field(0.5, description="reference speed of both cars (m/s), eq. (10)")
    w12: float = Field(1.0, gt=0, description="shared weight ω12 of eq. (11)")
    lambda_time: float = Field(1.0, ge=0, description="λ_time of eq. (15)")
    lambda_acce: float = Field(5.0, ge=0, description="λ_acce of eq. (15)")
    lambda_coll: float = Field(1e4, ge=0, description="λ_coll of eq. (15)")
    collision_sharpness: float = Field(
        3000.0, gt=0, description="μ in sigmoid(μ g_coll) of eq. (15), 1/m²")
    initial: Literal["random", "grid"] = Field(
        "random", description="i.i.d. uniform initial conditions, or a grid indexed by the seed")
    grid_levels: int = Field(3, ge=2, le=50, description="levels per coordinate of the grid")
    hdvs: Literal[1, 2] = Field(1, description="HDVs on the conflicting lane (§IV-C: 2)")
    hdv_gap: float = Field(0.8, gt=0, description="initial gap of the second HDV behind the first")
    hdv_min_gap: float = Field(0.25, ge=0, description="standstill gap a following HDV keeps (m)")
    hdv_headway: float = Field(0.5, ge=0, description="time headway a following HDV keeps (s)")
    estimate_online: bool = Field(
        False, description="the MPC uses the moving-horizon IRL estimate of θ, not the truth")
    irl_window: int = Field(20, ge=2, description="G: HDV steps in the IRL window")
    irl_prior: tuple[float, float] = Field((0.0, 0.0), description="IRL prior θ (log10 ω2)")

    @model_validator(mode="after")
    def _check(self) -> CavParams:
        for lo, hi in (("v_min", "v_max"), ("u_min", "u_max"), ("p0_low", "p0_high"),
                       ("v0_low", "v0_high")):
            if not getattr(self, lo) < getattr(self, hi):
                raise ValueError(f"{lo} must be < {hi}")
        if not self.u_min < 0 < self.u_max:
            raise ValueError("u_min < 0 < u_max is required (the cars must be able to brake)")
        if self.p0_high >= 0:
            raise ValueError("p0_high must be < 0: the cars start before the conflict point")
        if self.exit_position <= 0:
            raise ValueError("exit_position must be > 0 (after the conflict point)")
        return self
