"""Settings of the drive-wide focal-length refinement (fusionloc.focal)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class FocalConfig(BaseModel):
    """Self-calibration of the focal length against the city model, combined over a drive's good fixes."""

    model_config = ConfigDict(extra="forbid")

    refine: Literal["auto", "on", "off"] = Field(
        "auto", description="refine the focal length across the drive against the city model before the run's "
        "frames are localised: auto where camera.json's intrinsics come from EXIF (phones round the focal "
        "length by a few per cent), on / off force it")
    first_pass_frames: int = Field(40, ge=2, description="frames (evenly spread) localised with the initial focal "
                                   "to find the fixes that calibrate it: each costs a frame of the run")
    rounds: int = Field(2, ge=1, le=5, description="first pass and estimate repeated from the refined focal: a "
                        "focal far off gives fewer and compensated fixes, a closer one better views")
    rounds_tolerance_rel: float = Field(0.005, ge=0, description="no further round once a round moved the focal "
                                        "by less than this (or than its sigma)")
    max_frames: int = Field(12, ge=1, description="at most this many of those fixes (most edge inliers, spread "
                            "over the drive) are self-calibrated")
    min_frames: int = Field(3, ge=1, description="fewer usable frames than this: the initial focal is kept, "
                            "since one or two views cannot show a wrong basin")
    method: Literal["profile", "joint"] = Field(
        "profile", description="profile: the views' summed cost over a grid of focal scales, each view's pose "
        "re-optimised at each (from where the focal's trade with the position predicts it); joint: one focal and "
        "every view's pose adjusted together from the fixes, which stays in the basin the fixes compensated the "
        "focal in (docs/focal.md compares them)")
    profile_step: float = Field(0.02, gt=0, description="spacing of the profile's grid in log focal scale")
    levels: int = Field(1, ge=1, le=6, description="joint: pyramid levels, coarsest first; the coarser levels' "
                        "wider truncation lets the focal drift along its valley with the position")
    iterations: int = Field(10, ge=1, description="Levenberg-Marquardt iterations of each pose optimisation "
                            "(joint: per level)")
    max_frame_sigma_rel: float = Field(0.05, gt=0, description="joint: a view whose focal sigma (relative) is above "
                                       "this is not used: its view does not observe the focal (one flat facade)")
    max_change_rel: float = Field(0.12, gt=0, lt=1, description="the focal is searched within this relative "
                                  "change of the initial one (EXIF focal lengths are a few per cent off)")
    prior_sigma_rel: float = Field(0.03, ge=0, description="the initial focal's own 1-sigma (relative; EXIF "
                                   "focal lengths are a few per cent off): views that give the focal no better "
                                   "than this leave it as it is (a few LoD2 views can move it the wrong way); "
                                   "0: no such test")
    outlier_mad: float = Field(3.0, gt=0, description="frames further than this many robust sigmas (1.4826 MAD) "
                               "from the frames' median focal are left out of the combination")
