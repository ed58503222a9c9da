"""Tunables of the fusion back end (GTSAM batch / iSAM2 smoother, iterated EKF); the measurement models'
settings live with the models (fusionloc.measurements.config) and are re-exported here.

Metres, degrees and seconds at this edge; the estimators convert to radians inside.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from fusionloc.measurements.config import (
    CompassModelConfig,
    CorroborationConfig,
    CourseCheckConfig,
    GnssBiasConfig,
    GnssCheckConfig,
    GnssModelConfig,
    LodModelError,
    MapFixModelConfig,
    MotionModelConfig,
    RobustConfig,
)

__all__ = ["CompassModelConfig", "CorroborationConfig", "CourseCheckConfig", "GnssBiasConfig", "GnssCheckConfig",
           "GnssModelConfig",
           "LodModelError", "MapFixModelConfig", "MotionModelConfig", "RobustConfig", "Isam2Config", "LmConfig",
           "EkfConfig", "FusionConfig"]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Isam2Config(_Strict):
    solver: Literal["custom", "compiled"] = Field(
        default="custom", description="custom: Python custom factors (motion, upright, the GNSS bias chain); "
        "compiled: the compiled batch's factors (fusion/compiled.py), faster per update, GNSS as white noise "
        "without bias states, the mount fixed")
    relinearize_threshold: float = Field(default=0.01, gt=0)
    relinearize_skip: int = Field(default=1, ge=1)
    extra_updates: int = Field(default=1, ge=0, description="extra ISAM2.update() calls per frame (re-linearisation)")
    lag_s: float | None = Field(default=5.0, gt=0, description="keep only the last lag_s seconds of states in iSAM2 "
                                "(GTSAM's IncrementalFixedLagSmoother; older ones are marginalised, which keeps "
                                "each update O(1)); None: keep all.  With mount self-calibration all states "
                                "are kept.")
    report: Literal["lagged", "causal", "final"] = Field(
        default="lagged", description="which estimate of each state is reported: 'lagged', as it leaves the lag window "
        "(the fixed-lag smoother: measurements up to lag_s after it; without a lag, as 'final'); 'causal', "
        "right after its own measurements (the filtering estimate, as the EKF's); 'final', at the end of the "
        "drive (every state is kept: lag_s is not applied; the graph is the batch smoother's from the state its "
        "causal start-up sets on, not before it)")


class LmConfig(_Strict):
    solver: Literal["auto", "gtsam", "compiled", "sparse"] = Field(
        default="auto", description="gtsam: GTSAM's LevenbergMarquardtOptimizer over the factor graph (Python "
        "custom factors for motion, upright and the GNSS bias); compiled: GTSAM on its compiled factors only "
        "(fusion/compiled.py: the WNOA motion prior, GNSS as white noise); sparse: the custom graph's model "
        "solved by fusion/sparse.py (numpy, a cross-check); auto: gtsam up to gtsam_max_states states and "
        "whenever the mount is self-calibrated, compiled above, since custom factors are slow on long drives")
    gtsam_max_states: int = Field(default=600, ge=1)
    max_iterations: int = Field(default=100, ge=1)
    relative_error_tol: float = Field(default=1e-5, gt=0)
    absolute_error_tol: float = Field(default=1e-6, gt=0)
    lambda_initial: float = Field(default=1e-3, gt=0)
    variance_components: int = Field(default=1, ge=0, description="re-solves with each sensor's noise scaled by "
                                     "its median whitened residual (>= 1) from the previous solve: honest "
                                     "covariances when a matcher under-states its own; 0: off")
    gnss_correlation: bool = Field(default=True, description="with variance_components, where the batch takes GNSS as "
                                   "white noise (the sparse solver, or gnss.bias.estimators without 'batch'): "
                                   "also scale the GNSS noise by the integrated autocorrelation of its residuals "
                                   "(multipath bias taken as white noise makes GNSS outvote everything)")
    map_fix_correlation: bool = Field(default=False, description="with variance_components: also scale the map-fix "
                                      "noise by the integrated autocorrelation of their body-position residuals, "
                                      "since a LoD2 fix behind along the street is behind in the next frames too; "
                                      "off, as it helps or hurts depending on the matcher")
    huber_warm_start: bool = Field(default=True, description="with a Cauchy kernel anywhere, solve with Huber first "
                                   "(convex) and start the Cauchy solve from there")
    warm_start_iterations: int = Field(default=5, ge=1, description="LM iterations of the Huber warm start")


class EkfConfig(_Strict):
    max_iterations: int = Field(default=10, ge=1, description="iterated update: Gauss-Newton steps per measurement")
    tolerance: float = Field(default=1e-6, gt=0, description="stop when the state correction's norm falls below")
    gate_probability: float = Field(default=0.999, gt=0, lt=1, description="chi-square innovation gate; "
                                    "a measurement whose NIS exceeds the quantile is rejected")
    robust: bool = Field(default=False, description="reweight each update with its measurement's robust kernel "
                         "(fusion.gnss.robust, fusion.map_fix.robust: the graph's kernels) on the innovation "
                         "whitened by its covariance S")
    gate_gnss: bool = Field(default=True, description="the innovation gate on GNSS fixes (kind 'gnss')")
    gate_map_fix: bool = Field(default=True, description="the innovation gate on map fixes (kind 'map_fix')")
    gate_warmup: int = Field(default=3, ge=0, description="the first N measurements are never gated (the state "
                             "is still uninformed)")
    gate_reset_after: int = Field(
        default=4, ge=1, description="after this many consecutive rejected GNSS fixes (or map fixes) the filter's "
        "uncertainty is inflated to the innovation and the measurement is taken: an over-confident state "
        "(after wrong map fixes, or after GNSS whose correlated errors were taken as white) must not lock "
        "out the sensor that would correct it")
    gate_reset_map_fix: bool = Field(default=True, description="the lock-out reset for map fixes too (else GNSS only)")
    map_fix_confirms: bool = Field(default=True, description="an accepted map fix ends a run of rejected GNSS fixes: "
                                   "the state was just confirmed, so GNSS rejected meanwhile is an NLOS episode, "
                                   "not a lock-out")


class FusionConfig(_Strict):
    """Fusion settings; see each sub-model."""

    gnss: GnssModelConfig = GnssModelConfig()
    map_fix: MapFixModelConfig = MapFixModelConfig()
    compass: CompassModelConfig = CompassModelConfig()
    motion: MotionModelConfig = MotionModelConfig()
    isam2: Isam2Config = Isam2Config()
    lm: LmConfig = LmConfig()
    ekf: EkfConfig = EkfConfig()
    self_calibrate_mount: bool = Field(default=False, description="estimate T_body_cam (batch, iSAM2): one Pose3 "
                                       "variable shared by every map-fix factor, prior = the given mount")
    mount_prior_sigma_m: float = Field(default=0.05, gt=0)
    mount_prior_sigma_deg: float = Field(default=2.0, gt=0)
    time_tolerance: float = Field(default=0.05, ge=0, description="a measurement within this many seconds of a "
                                  "frame time attaches to that frame's state; others get their own state")
    covariance: bool = Field(default=True, description="compute marginal covariances per pose (batch, iSAM2)")
    smoothers_gate_gnss: bool = Field(default=True, description="batch and iSAM2 leave out the GNSS fixes that the "
                                      "causal filter's innovation gate refuses (ekf.gate_probability): their "
                                      "kernels weigh fixes against each other, so a long NLOS run outvotes the "
                                      "map fixes, which a state confirmed by earlier fixes tests it against")
