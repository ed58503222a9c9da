"""Settings of the measurement models (GNSS, map fixes, motion): each plug-in reads its own.

Metres, degrees and seconds at this edge; the models convert to radians inside.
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
    parameter: float = Field(default=1.345, gt=0)


class GnssBiasConfig(_Strict):
    """The slowly varying part of the GNSS error (multipath: a first-order Gauss-Markov process) as
    states of the factor graph: GNSS then tells the motion between fixes well and the absolute position
    only as well as the bias allows, and a bias learnt where map fixes are good carries over a stretch
    of bad ones.  Taken as white noise instead, a few seconds of correlated fixes outvote every map fix.

    ``estimators``: the graph estimators that carry the bias states (both by default, so that iSAM2 with
    ``report = "final"`` holds the batch smoother's factors from its causal start on); the EKF takes GNSS as
    white noise."""

    estimators: list[Literal["isam2", "batch"]] = ["isam2", "batch"]
    fraction: float = Field(default=0.8, ge=0, lt=1, description="share of each fix's stated variance that is "
                            "bias; the floor's addition is white: a receiver stating centimetres states no multipath")
    tau_s: float = Field(default=30.0, gt=0, description="correlation time of urban multipath")
    robust: RobustConfig = Field(
        default=RobustConfig(), description="M-estimator on the bias chain (the first bias's prior and each "
        "Gauss-Markov step): with one the bias can jump into an NLOS episode at the cost of one outlier, "
        "not of every fix in the episode")


class CompassModelConfig(_Strict):
    """How a photo's compass heading (EXIF GPSImgDirection) enters: the direction of the optical axis, with
    ``sigma_deg`` about the vertical and ``vertical_sigma_deg`` in elevation (the compass does not measure the
    tilt; a loose level keeps the factor to the heading), and the image's roll about the optical axis within
    ``roll_sigma_deg`` (a photo is taken upright, the importer applies its EXIF orientation): with the heading
    alone that roll is free, and a filter started by the compass lets it wander."""

    enabled: bool = Field(default=True, description="use the photos' compass where they carry one")
    sigma_deg: float = Field(default=15.0, gt=0, description="how far off a phone's compass may be: its "
                             "magnetometer is pulled by steel, cars and the phone's own case")
    vertical_sigma_deg: float = Field(default=45.0, gt=0)
    roll_sigma_deg: float = Field(default=10.0, gt=0)
    robust: RobustConfig = Field(default=RobustConfig(kernel="huber", parameter=1.345),
                                 description="a compass near a steel frame is off by tens of degrees")


class GnssModelConfig(_Strict):
    """How the GNSS fixes enter: the receiver's sigma, optionally replaced and floored.

    ``sigma_override_m`` (E, N, U) replaces the reported sigma when set; ``sigma_floor_m`` is a lower
    bound on every axis (receivers report optimistic sigmas in street canyons)."""

    sigma_override_m: tuple[float, float, float] | None = None
    sigma_floor_m: float = Field(default=1.0, ge=0)
    sigma_scale: float = Field(default=1.0, gt=0, description="multiplies the (reported or overridden) sigma")
    bias: GnssBiasConfig = GnssBiasConfig()
    robust: RobustConfig = Field(
        default=RobustConfig(kernel="cauchy", parameter=2.385),
        description="redescending, so that a multipath-biased stretch counts less than the map fixes that "
        "disagree with it")


class LodModelError(_Strict):
    """The city model's own error (generalisation, georeferencing) added to a map fix's covariance."""

    position_m: float = Field(default=0.3, ge=0)
    rotation_deg: float = Field(default=0.5, ge=0)


class GnssCheckConfig(_Strict):
    """Each map fix against the GNSS track just before it (causal): a fix whose body position disagrees
    with the GNSS more than its covariance and the GNSS sigma allow gets its covariance inflated until it
    agrees at ``probability`` (chi-square, horizontal).  The matcher's covariance is often metres too
    small; GNSS is an independent witness, and this keeps a wrong fix from locking an estimator."""

    enabled: bool = True
    window_s: float = Field(default=1.5, gt=0, description="GNSS fixes in [t - window_s, t] fit a line evaluated at t")
    max_age_s: float = Field(default=1.0, gt=0, description="no check when the latest GNSS fix is older")
    probability: float = Field(default=0.9, gt=0, lt=1)
    motion_sigma_m: float = Field(default=0.5, ge=0, description="added to the GNSS sigma for the line fit's "
                                  "extrapolation over the window (turns, speed changes)")
    max_scale: float = Field(default=1e4, ge=1, description="the largest covariance inflation")


class CourseCheckConfig(_Strict):
    """Each map fix's heading against the course over ground of the GNSS track around it: a car moves where it
    points, so a fix whose yaw contradicts the course beyond the chi-square of both sigmas sits in a wrong basin
    (its position is then wrong too) and gets its whole covariance inflated until it agrees.  The course comes
    from every GNSS fix, those the smoothers refuse included: an NLOS shift moves the track, not its direction."""

    enabled: bool = True
    window_s: float = Field(default=3.0, gt=0, description="GNSS fixes within this many seconds before the fix (and "
                            "after it, up to the estimator's lookahead) fit the line whose direction is the course")
    probability: float = Field(default=0.999, gt=0, lt=1, description="chi-square probability (1 dof) of the "
                               "heading test")
    sigma_deg: float = Field(default=3.0, ge=0, description="added to the course's sigma: side slip, the mount's "
                             "yaw and a GNSS track's slow drift (NLOS), which the fit's scatter does not show")
    max_scale: float = Field(default=1e4, ge=1, description="the largest covariance inflation")


class CorroborationConfig(_Strict):
    """Each map fix against the fixes near it in time: two fixes that agree on the motion between them, as the
    GNSS track measures it (its multipath bias cancels over seconds), are unlikely to be wrong the same way.  A
    fix that no neighbour confirms has its covariance floored at the GNSS's horizontal one, so that one
    confident wrong fix cannot outvote the GNSS (through the bias states it would move a whole stretch)."""

    enabled: bool = True
    window_s: float = Field(default=10.0, gt=0, description="neighbours within this many seconds may confirm a fix")
    probability: float = Field(default=0.95, gt=0, lt=1, description="chi-square probability (horizontal) of "
                               "the agreement test between two fixes")
    min_confirmations: int = Field(default=2, ge=1, description="neighbours that must confirm a fix: two wrong "
                                   "fixes may agree by chance, three rarely do")
    ekf_lookahead_s: float = Field(default=1.0, ge=0, description="the EKF takes a fix once the fixes up to this "
                                   "many seconds later may confirm it (a decision delay): with earlier ones only, "
                                   "a drive's first fixes never count, and a GNSS burst at its start wins")


class MapFixModelConfig(_Strict):
    """How the map fixes (camera poses from resection) enter."""

    model_error: dict[str, LodModelError] = Field(
        default_factory=lambda: {
            "1": LodModelError(position_m=1.0, rotation_deg=1.0),
            "2": LodModelError(position_m=0.3, rotation_deg=0.5),
            "3": LodModelError(position_m=0.05, rotation_deg=0.1),
        },
        description="per LoD ('1', '2', '3'): coarser models are off by more, however well the image matched; "
        "an unknown LoD uses the LoD2 entry")
    cov_scale: float = Field(default=1.0, gt=0, description="multiplies MapFix.cov before the model error is added")
    robust: RobustConfig = RobustConfig(kernel="cauchy", parameter=2.385)
    gnss_check: GnssCheckConfig = GnssCheckConfig()
    course_check: CourseCheckConfig = CourseCheckConfig()
    corroboration: CorroborationConfig = CorroborationConfig()

    def error_for(self, lod: int) -> LodModelError:
        return self.model_error.get(str(int(lod)), self.model_error.get("2", LodModelError()))


class MotionModelConfig(_Strict):
    """Constant body twist (velocity and angular rate in the body frame), driven by white noise.

    Spectral densities: linear acceleration ``accel_sigma`` (m/s^2/sqrt(Hz)) and angular acceleration
    ``angular_accel_sigma_deg`` (deg/s^2/sqrt(Hz)), scaled per body axis (x forward, y left, z up): a car
    accelerates and yaws much more than it slips sideways, bounces or rolls."""

    accel_sigma: float = Field(default=1.0, gt=0)
    accel_axis_scale: tuple[float, float, float] = (1.0, 0.3, 0.2)
    angular_accel_sigma_deg: float = Field(default=10.0, gt=0)
    angular_axis_scale: tuple[float, float, float] = (0.2, 0.2, 1.0)
    nonholonomic_sigma: float = Field(default=0.1, ge=0, description="pseudo-measurement v_body[y, z] = 0 at every "
                                      "state (m/s), since a car does not slip sideways; 0 switches it off")
    upright_sigma_deg: tuple[float, float] = Field(
        default=(3.0, 10.0), description="pseudo-measurement body up = world up at every state, sigma (roll, pitch) in "
        "degrees, so that a biased GNSS fix is not explained by a roll swinging the antenna; roll 0: off")
    max_dt: float = Field(default=5.0, gt=0, description="gaps longer than this get their noise inflated by "
                          "dt / max_dt on top (the model is weak over long gaps)")
    first_pose_sigma_m: float = Field(default=50.0, gt=0, description="weak prior on the first pose (position)")
    first_pose_sigma_deg: float = Field(default=180.0, gt=0, description="weak prior on the first pose (rotation)")
    first_velocity_sigma: float = Field(default=20.0, gt=0, description="weak prior on the first velocity (m/s), "
                                        "scaled per axis by accel_axis_scale")
    first_rate_sigma_deg: float = Field(default=30.0, gt=0, description="weak prior on the first angular rate "
                                        "(deg/s), scaled per axis by angular_axis_scale")
