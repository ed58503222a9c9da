"""Tunables of the spatial resection (robust initialisation, Gauss-Markov adjustment, outlier tests)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class ResectionConfig(BaseModel):
    """Spatial resection settings.  Pixels for image quantities, metres and degrees for pose gates."""

    model_config = ConfigDict(extra="forbid")

    # --- observations
    sigma_px: float = Field(1.0, gt=0, description="a-priori standard deviation of one image coordinate (px)")

    # --- initialisation
    init: Literal["ransac", "prior", "dlt"] = Field(
        "ransac", description="ransac: LO-RANSAC over minimal P3P samples (+ the prior as a hypothesis); "
        "prior: start from T_world_cam_init, no RANSAC; dlt: direct linear transform on all points")
    min_points: int = Field(4, ge=4, description="fewer correspondences than this: fail 'too few points'")
    ransac_min_points: int = Field(8, ge=4, description="below this many points RANSAC is skipped and the "
                                   "adjustment starts from the better of the prior and a PnP solution")
    min_inliers: int = Field(6, ge=4, description="fewer inliers than this after RANSAC: fail 'too few points'")
    ransac_threshold_px: float = Field(4.0, gt=0, description="inlier threshold on the reprojection error (px)")
    ransac_confidence: float = Field(0.999, gt=0, lt=1)
    ransac_max_iterations: int = Field(1000, ge=1)
    ransac_min_iterations: int = Field(10, ge=1)
    local_optimisation: bool = Field(True, description="LO-RANSAC: refine each new best hypothesis on its inliers")
    seed: int = Field(0, description="random seed of the sampler (results are reproducible)")

    # --- Gauss-Markov adjustment (Gauss-Newton, Levenberg-Marquardt damping only when a step fails)
    max_iterations: int = Field(30, ge=1)
    step_tol_rad: float = Field(1e-9, gt=0, description="converged when the rotation step is below this ...")
    step_tol_m: float = Field(1e-7, gt=0, description="... and the translation step is below this")
    step_tol_sigma: float = Field(1e-5, gt=0, description="... or every step component is below this fraction "
                                  "of its a-priori standard deviation")
    max_condition: float = Field(1e10, gt=1, description="condition number of the (Jacobi-scaled) normal "
                                 "matrix above which the geometry counts as degenerate")
    covariance_scale: Literal["auto", "aposteriori", "apriori"] = Field(
        "auto", description="cov = s * Qxx: apriori s=1 (sigma_px is right); aposteriori s=sigma0^2; "
        "auto: sigma0^2 only when the redundancy is at least min_redundancy_aposteriori and the global "
        "test says the a-priori noise is too small, else 1")
    min_redundancy_aposteriori: int = Field(10, ge=1)
    global_test_alpha: float = Field(0.01, gt=0, lt=1)

    # --- data snooping
    snooping: Literal["auto", "baarda", "pope", "off"] = Field(
        "auto", description="per-point outlier test on the adjusted residuals, removing the worst point and "
        "re-adjusting until none fails: baarda uses the a-priori sigma, pope an a-posteriori (leave-one-out) "
        "sigma; auto: baarda while the global test accepts the a-priori sigma, else pope")
    snooping_alpha: float = Field(0.001, gt=0, lt=1, description="significance level of one point's test")
    max_snooping_fraction: float = Field(0.3, ge=0, le=1, description="remove at most this fraction of the "
                                         "RANSAC inliers by data snooping")
    min_point_redundancy: float = Field(0.05, ge=0, description="points whose redundancy number (per "
                                        "coordinate) is below this are not tested (uncontrolled)")

    # --- gate against the prior
    prior_gate_m: float | None = Field(30.0, gt=0, description="fail 'far from prior' beyond this distance")
    prior_gate_deg: float | None = Field(30.0, gt=0, description="fail 'far from prior' beyond this rotation")
