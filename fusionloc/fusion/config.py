"""Tunables of the fusion back end (GTSAM batch / iSAM2 smoother, iterated EKF, causal predictor).

Metres, degrees and seconds at this edge; the estimators convert to radians inside.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class RobustConfig(_Strict):
    """An M-estimator for one measurement type; ``parameter`` is the kernel width in whitened units
    (sigmas): Huber k (1.345 = 95 % efficiency), Cauchy c (2.385 = 95 % efficiency)."""

    kernel: Literal["none", "huber", "cauchy"] = "none"
    parameter: float = Field(1.345, gt=0)


class GnssBiasConfig(_Strict):
    """The slowly varying part of the GNSS error (multipath: a first-order Gauss-Markov process) as
    states of the factor graph: GNSS then tells the motion between fixes well and the absolute position
    only as well as the bias allows, and a bias learnt where map fixes are good carries over a stretch
    of bad ones.  Taken as white noise instead, a few seconds of correlated fixes outvote every map fix.

    ``estimators``: where the bias states are used.  Default both graph estimators, so the batch smoother
    is the full-information smoother of iSAM2's model (iSAM2 with ``report = "final"`` gives the batch
    solution).  Taken as white noise in the batch (even with the GNSS noise scaled by its residuals'
    autocorrelation), a multipath bias of metres outvoted weak map fixes: on the demo drives' LoD2 fixes
    seed 1 gave 0.57 m (bias states 0.39 m), and with every 2nd or 3rd fix 2.6-2.9 m where bias states
    gave 0.47-0.65 m (bench/fusion.py --replay).  The EKF (the Vogel baseline) and the sparse batch solver
    (long drives) model GNSS as white noise."""

    estimators: list[Literal["isam2", "batch"]] = ["isam2", "batch"]
    fraction: float = Field(0.8, ge=0, lt=1, description="share of each fix's stated variance (reported or "
                            "overridden, scaled) that is bias; the rest, and whatever sigma_floor_m adds, is white "
                            "noise (a receiver stating 5 cm states no multipath: floored to 1 m it stays 16 fixes' "
                            "worth of absolute position, not one)")
    tau_s: float = Field(30.0, gt=0, description="correlation time (urban multipath: 10-60 s)")


class GnssModelConfig(_Strict):
    """How the GNSS fixes enter: the receiver's sigma, optionally replaced and floored.

    ``sigma_override_m`` (E, N, U) replaces the reported sigma when set; ``sigma_floor_m`` is a lower
    bound on every axis (receivers report optimistic sigmas in street canyons)."""

    sigma_override_m: tuple[float, float, float] | None = None
    sigma_floor_m: float = Field(1.0, ge=0)
    sigma_scale: float = Field(1.0, gt=0, description="multiplies the (reported or overridden) sigma")
    bias: GnssBiasConfig = GnssBiasConfig()
    robust: RobustConfig = Field(
        RobustConfig(kernel="cauchy", parameter=2.385),
        description="Cauchy: on the pipeline's drives a multipath-biased stretch then counts less than the map "
        "fixes that disagree with it (Huber let the GNSS, taken as white noise, outvote good fixes)")


class LodModelError(_Strict):
    """The city model's own error (generalisation, georeferencing) added to a map fix's covariance."""

    position_m: float = Field(0.3, ge=0)
    rotation_deg: float = Field(0.5, ge=0)


class GnssCheckConfig(_Strict):
    """Each map fix against the GNSS track just before it (causal): a fix whose body position disagrees
    with the GNSS more than its covariance and the GNSS sigma allow gets its covariance inflated until it
    agrees at ``probability`` (chi-square, horizontal).  The matcher's covariance is often metres too
    small; GNSS is an independent witness, and this keeps a wrong fix from locking an estimator."""

    enabled: bool = True
    window_s: float = Field(1.5, gt=0, description="GNSS fixes in [t - window_s, t] fit a line evaluated at t")
    max_age_s: float = Field(1.0, gt=0, description="no check when the latest GNSS fix is older")
    probability: float = Field(0.9, gt=0, lt=1)
    motion_sigma_m: float = Field(0.5, ge=0, description="added to the GNSS sigma for the line fit's "
                                  "extrapolation over the window (turns, speed changes)")
    max_scale: float = Field(1e4, ge=1, description="the largest covariance inflation")


class MapFixModelConfig(_Strict):
    """How the map fixes (camera poses from resection) enter."""

    model_error: dict[str, LodModelError] = Field(
        default_factory=lambda: {
            "1": LodModelError(position_m=1.0, rotation_deg=1.0),
            "2": LodModelError(position_m=0.3, rotation_deg=0.5),
            "3": LodModelError(position_m=0.05, rotation_deg=0.1),  # demo seeds 0/1: batch NEES 2 -> 3-4
        },
        description="per LoD ('1', '2', '3'); an unknown LoD uses the LoD2 entry")
    cov_scale: float = Field(1.0, gt=0, description="multiplies MapFix.cov before the model error is added")
    robust: RobustConfig = RobustConfig(kernel="cauchy", parameter=2.385)
    gnss_check: GnssCheckConfig = GnssCheckConfig()

    def error_for(self, lod: int) -> LodModelError:
        return self.model_error.get(str(int(lod)), self.model_error.get("2", LodModelError()))


class MotionModelConfig(_Strict):
    """Constant body twist (velocity and angular rate in the body frame), driven by white noise.

    Spectral densities: linear acceleration ``accel_sigma`` (m/s^2/sqrt(Hz)) and angular acceleration
    ``angular_accel_sigma_deg`` (deg/s^2/sqrt(Hz)), scaled per body axis (x forward, y left, z up): a car
    accelerates and yaws much more than it slips sideways, bounces or rolls."""

    accel_sigma: float = Field(1.0, gt=0)
    accel_axis_scale: tuple[float, float, float] = (1.0, 0.3, 0.2)
    angular_accel_sigma_deg: float = Field(10.0, gt=0)
    angular_axis_scale: tuple[float, float, float] = (0.2, 0.2, 1.0)
    nonholonomic_sigma: float = Field(0.1, ge=0, description="pseudo-measurement v_body[y, z] = 0 at every "
                                      "state (m/s); 0 switches it off")
    upright_sigma_deg: tuple[float, float] = Field(
        (3.0, 10.0), description="pseudo-measurement body up = world up at every state, sigma (roll, pitch) in "
        "degrees: a car stays level within a few degrees of roll (roads climb more), and without it a biased "
        "GNSS fix is explained by a roll that swings the antenna sideways; roll 0 switches it off")
    max_dt: float = Field(5.0, gt=0, description="gaps longer than this get their noise inflated by "
                          "dt / max_dt on top (the model is weak over long gaps)")
    first_pose_sigma_m: float = Field(50.0, gt=0, description="weak prior on the first pose (position)")
    first_pose_sigma_deg: float = Field(180.0, gt=0, description="weak prior on the first pose (rotation)")
    first_velocity_sigma: float = Field(20.0, gt=0, description="weak prior on the first velocity (m/s), "
                                        "scaled per axis by accel_axis_scale")
    first_rate_sigma_deg: float = Field(30.0, gt=0, description="weak prior on the first angular rate "
                                        "(deg/s), scaled per axis by angular_axis_scale")


class Isam2Config(_Strict):
    relinearize_threshold: float = Field(0.01, gt=0)
    relinearize_skip: int = Field(1, ge=1)
    extra_updates: int = Field(1, ge=0, description="extra ISAM2.update() calls per frame (re-linearisation)")
    lag_s: float | None = Field(5.0, gt=0, description="keep only the last lag_s seconds of states in iSAM2 "
                                "(GTSAM's IncrementalFixedLagSmoother; older ones are marginalised, which keeps "
                                "each update O(1)); None: keep all.  With mount self-calibration all states "
                                "are kept.")
    report: Literal["lagged", "causal", "final"] = Field(
        "lagged", description="which estimate of each state is reported: 'lagged', as it leaves the lag window "
        "(the fixed-lag smoother: measurements up to lag_s after it; without a lag, as 'final'); 'causal', "
        "right after its own measurements (the filtering estimate, as the EKF's); 'final', at the end of the "
        "drive (every state is kept: lag_s is not applied, and iSAM2 then solves the batch smoother's graph)")


class LmConfig(_Strict):
    solver: Literal["auto", "gtsam", "sparse"] = Field(
        "auto", description="gtsam: GTSAM's LevenbergMarquardtOptimizer over the factor graph; sparse: the "
        "same model solved by fusion/sparse.py (vectorised, O(N)); auto: gtsam up to gtsam_max_states "
        "states and whenever the mount is self-calibrated, sparse above (GTSAM's Python custom factors "
        "cost O(N) per call inside its optimizers)")
    gtsam_max_states: int = Field(600, ge=1)
    max_iterations: int = Field(100, ge=1)
    relative_error_tol: float = Field(1e-5, gt=0)
    absolute_error_tol: float = Field(1e-6, gt=0)
    lambda_initial: float = Field(1e-3, gt=0)
    variance_components: int = Field(1, ge=0, description="re-solves with each sensor's noise scaled by "
                                     "its median whitened residual (>= 1) from the previous solve: honest "
                                     "covariances when a matcher under-states its own; 0: off")
    gnss_correlation: bool = Field(True, description="with variance_components, where the batch takes GNSS as "
                                   "white noise (the sparse solver, or gnss.bias.estimators without 'batch'): "
                                   "also scale the GNSS noise by the integrated autocorrelation of its residuals "
                                   "(multipath bias taken as white noise makes GNSS outvote everything)")
    map_fix_correlation: bool = Field(False, description="with variance_components: also scale the map-fix "
                                      "noise by the integrated autocorrelation of their body-position residuals "
                                      "(a LoD2 fix behind along the street is behind in the next frames too); "
                                      "off: it helped on the session-2 matcher's fixes (demo seed 0 LoD2 batch "
                                      "0.69 -> 0.54 m), hurt on the region-search matcher's (seed 2 LoD2 "
                                      "0.94 -> 1.35 m)")
    huber_warm_start: bool = Field(True, description="with a Cauchy kernel anywhere, solve with Huber first "
                                   "(convex) and start the Cauchy solve from there")
    warm_start_iterations: int = Field(5, ge=1, description="LM iterations of the Huber warm start")


class EkfConfig(_Strict):
    max_iterations: int = Field(10, ge=1, description="iterated update: Gauss-Newton steps per measurement")
    tolerance: float = Field(1e-6, gt=0, description="stop when the state correction's norm falls below")
    gate_probability: float = Field(0.999, gt=0, lt=1, description="chi-square innovation gate; "
                                    "a measurement whose NIS exceeds the quantile is rejected")
    robust: bool = Field(False, description="reweight each update with its measurement's robust kernel "
                         "(fusion.gnss.robust, fusion.map_fix.robust: the graph's kernels) on the innovation "
                         "whitened by its covariance S")
    gate_gnss: bool = True
    gate_map_fix: bool = True
    gate_warmup: int = Field(3, ge=0, description="the first N measurements are never gated (the state "
                             "is still uninformed)")
    gate_reset_after: int = Field(
        4, ge=1, description="after this many consecutive rejected GNSS fixes (or map fixes) the filter's "
        "uncertainty is inflated to the innovation and the measurement is taken: an over-confident state "
        "(after wrong map fixes, or after GNSS whose correlated errors were taken as white) must not lock "
        "out the sensor that would correct it")
    gate_reset_map_fix: bool = Field(True, description="the lock-out reset for map fixes too (else GNSS only)")
    map_fix_confirms: bool = Field(True, description="an accepted map fix ends a run of rejected GNSS fixes: "
                                   "the state was just confirmed, so GNSS rejected meanwhile is an NLOS episode "
                                   "(they last seconds: 4 fixes at 5 Hz), not a lock-out (demo seed 2: without "
                                   "it the EKF took a 30 m NLOS episode after 0.8 s)")


class FusionConfig(_Strict):
    """Fusion settings; see each sub-model."""

    gnss: GnssModelConfig = GnssModelConfig()
    map_fix: MapFixModelConfig = MapFixModelConfig()
    motion: MotionModelConfig = MotionModelConfig()
    isam2: Isam2Config = Isam2Config()
    lm: LmConfig = LmConfig()
    ekf: EkfConfig = EkfConfig()
    self_calibrate_mount: bool = Field(False, description="estimate T_body_cam (batch, iSAM2): one Pose3 "
                                       "variable shared by every map-fix factor, prior = the given mount")
    mount_prior_sigma_m: float = Field(0.05, gt=0)
    mount_prior_sigma_deg: float = Field(2.0, gt=0)
    time_tolerance: float = Field(0.05, ge=0, description="a measurement within this many seconds of a "
                                  "frame time attaches to that frame's state; others get their own state")
    covariance: bool = Field(True, description="compute marginal covariances per pose (batch, iSAM2)")
