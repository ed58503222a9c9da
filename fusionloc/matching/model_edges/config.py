"""Tunables of the ``model_edges`` matcher (model edges at the prior pose aligned to the image's edges).

Pixels refer to the full-resolution image unless a name says otherwise; pose gates are in metres and
degrees (converted to radians inside the matcher).
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

EDGE_KINDS = ("silhouette", "depth", "crease", "openings")


class ModelEdgesConfig(BaseModel):
    """Settings of the model-edge alignment (a robust, coarse-to-fine chamfer alignment of the 6-DoF pose)."""

    model_config = ConfigDict(extra="forbid")

    # --- working resolution and pyramid
    work_width: int = Field(640, ge=64, description="the image is first resized to at most this width; the "
                            "finest pyramid level works at this resolution (speed)")
    render_width: int = Field(640, ge=64, description="the virtual image for this matcher is rendered at most "
                              "this wide (the frontend asks ModelEdgesMatcher.render_camera; re-renders too)")
    pyramid_levels: int = Field(3, ge=1, le=6, description="coarse-to-fine levels (each halves the resolution)")

    # --- coarse region alignment (needs a building mask; a Cityscapes mask also gives the sky)
    region_search: bool = Field(True, description="first align the model's silhouette to the segmentation "
                                "(building / sky regions: a wide basin) by a cross-entropy search around the "
                                "prior, then align the edges from there (fusionloc.matching.region_align)")
    region_sigma_m: float = Field(5.0, gt=0, description="spread of the region search in position (per axis)")
    region_sigma_deg: float = Field(5.0, gt=0, description="... and in orientation (per axis)")
    region_width: int = Field(64, ge=16, le=400, description="width of the small images the search casts")
    region_samples: int = Field(64, ge=8, description="poses per search iteration")
    region_elites: int = Field(12, ge=7, description="best poses of an iteration the next one is fitted to "
                               "(mean and full covariance)")
    region_smoothing: float = Field(0.7, gt=0, le=1, description="weight of the new fit against the previous "
                                    "one (1 = none; lower keeps the spread from collapsing too early)")
    region_iterations: int = Field(16, ge=1, description="search iterations")
    region_occluder_weight: float = Field(0.1, ge=0, le=1, description="cost of the model covering a pixel "
                                          "that is neither building nor sky (trees, cars: occluders), relative "
                                          "to covering sky or missing a building pixel")
    region_nonbuilding_weight: float = Field(0.5, ge=0, le=1, description="... without a sky mask (binary "
                                             "building masks): cost of covering any non-building pixel")
    region_cost: Literal["regions", "sky", "horizon"] = Field(
        "regions", description="what the region search scores: 'regions' building and sky, 'sky' the model's "
        "silhouette against the sky alone (a skyline match: needs no building label), 'horizon' building "
        "evidence above the horizon only (region_align; docs/skyline.md)")
    region_sky_miss_weight: float = Field(0.5, ge=0, le=1, description="skyline cost of a not-sky pixel above "
                                          "the model's top in its column, relative to the model covering sky "
                                          "(trees and poles rise above roofs too)")
    computed_masks_refined_at: Literal["prior", "region_pose", "both"] = Field(
        "prior", description="where the city model is rendered to refine computed masks (GrabCut): 'prior' "
        "before the region search; 'region_pose' after a region search on the unrefined masks "
        "(region_first_cost), whose pose then starts the edges: a cut drawn at the prior follows the prior; "
        "'both': the prior's order, and where it gives no fix the region pose's fix if the two agree "
        "(orders_agree_sigmas; twice the search time, docs/skyline.md)")
    orders_agree_sigmas: float = Field(3.0, gt=0, description="'both': the region pose's fix is kept only "
                                       "within this many sigmas (position, both covariances) of the prior "
                                       "order's candidate: a wrong basin reached from a cut drawn at a "
                                       "wrong region pose rarely matches the prior order's")
    region_first_cost: Literal["regions", "sky", "horizon"] = Field(
        "horizon", description="the region search's cost on the unrefined masks ('region_pose'): they label "
        "pavement and cars building, which lie below the horizon")
    region_pose_sigma_m: float = Field(2.0, gt=0, description="the region search's own position error: the "
                                       "band the refinement at its pose leaves to the photo (never wider "
                                       "than the prior's)")
    region_pose_sigma_deg: float = Field(2.0, gt=0, description="... and its rotation error (deg)")

    # --- image edges
    edge_detector: Literal["canny", "gradient"] = "canny"
    skyline_edges: bool | Literal["computed_masks"] = Field(
        False, description="the sky mask's outline as the only image edge and the model's silhouette (its "
        "top and sides) as the only model edge, on every level: the one edge a LoD2 model explains where the "
        "facades' texture, shadows and paving are clutter; 'computed_masks': only where the segmentation "
        "computed the masks; photo edges where a frame has no sky mask")
    clahe_clip: float = Field(0.0, ge=0, description="contrast-limited histogram equalisation before edge "
                              "detection (clip limit; 0 = off)")
    canny_low: float = Field(40.0, gt=0, description="Canny hysteresis low threshold (on the blurred grey image)")
    canny_high: float = Field(100.0, gt=0, description="Canny hysteresis high threshold")
    gradient_threshold: float = Field(30.0, gt=0, description="gradient magnitude threshold for 'gradient'")
    blur_sigma_px: float = Field(1.0, ge=0, description="Gaussian blur before edge detection (0 = none)")
    use_building_mask: bool = Field(True, description="keep only image edges near the building mask (if given)")
    mask_dilate_px: int = Field(8, ge=0, description="dilation of the building mask before restricting edges")
    mask_edges: bool = Field(True, description="the building mask's outline counts as an image edge")
    mask_only_levels: int = Field(2, ge=0, description="the coarsest this many levels (never the finest) use "
                                  "only the mask's outline as image edges when a mask is given (clean, wide basin)")
    occlusion_gate: bool = Field(True, description="model samples other than the silhouette that project "
                                 "outside the (dilated) building mask are occluded in the photo: outliers")
    occlusion_gate_silhouette: bool = Field(True, description="gate silhouette samples too (where the "
                                            "photo shows neither building nor sky: a car hiding the facade's "
                                            "foot; needs a sky mask or sky_std_max > 0)")
    occlusion_dilate_px: int = Field(2, ge=0, description="dilation of the mask for the occlusion gate (px of "
                                     "each pyramid level)")
    use_sky_mask: bool = Field(True, description="with a sky mask (Cityscapes), the building mask's outline "
                               "counts as an edge only against the sky, and model samples may project onto "
                               "building or sky only (cars, trees, poles hide the model's edges behind them)")
    sky_std_max: float = Field(0.0, ge=0, description="non-building pixels whose 7x7 grey std is below this "
                               "are open background (sky): only the mask's outline against them counts as an "
                               "edge, and any model sample may project there; textured non-building pixels "
                               "(trees, cars) are occluders (0 = off)")
    n_orientation_bins: int = Field(4, ge=1, le=16, description="oriented chamfer: edge-direction bins of the "
                                    "distance transforms (1 = plain chamfer)")
    dt_truncate_px: float = Field(10.0, gt=0, description="image edges farther than this from a projected sample "
                                  "(px of each pyramid level) do not attract it")

    # --- model edges
    edge_kinds: list[str] = Field(list(EDGE_KINDS), description="which model edges to use: silhouette (model vs "
                                  "sky), depth (depth discontinuities), crease (normal change), openings "
                                  "(window/door outlines, LoD3)")
    coarse_edge_kinds: list[str] = Field(["silhouette", "depth", "crease"], description="model edges used on "
                                         "the coarser levels (the finest uses edge_kinds)")
    bottom_outlines: bool = Field(True, description="use the model's and the mask's lower outlines (facade "
                                  "on the ground; in photos often hidden by cars, kerbs and people)")
    depth_jump_rel: float = Field(0.05, gt=0, description="relative depth jump that makes a depth edge")
    crease_angle_deg: float = Field(20.0, gt=0, lt=180, description="normal change that makes a crease")
    max_depth_m: float = Field(150.0, gt=0, description="model edges farther than this are not used")
    max_points: int = Field(1000, ge=20, description="at most this many model edge samples (subsampled evenly)")
    min_points: int = Field(40, ge=6, description="fewer model edge samples than this: fail 'too few model edges'")
    min_image_edge_px: int = Field(200, ge=1, description="fewer image edge pixels than this: fail")

    # --- robust optimisation
    loss: Literal["huber", "cauchy", "l2"] = Field("cauchy", description="robust loss of the edge distances: "
                                                   "Cauchy lets clutter (window edges LoD2 lacks, trees) pull "
                                                   "less than Huber")
    loss_scale_px: float = Field(2.0, gt=0, description="robust loss scale (px of each pyramid level)")
    reverse_weight: float = Field(1.0, ge=0, description="weight of the image-to-model chamfer term (each image "
                                  "edge to its nearest projected model edge) relative to the model-to-image term; "
                                  "0 = one-sided chamfer")
    reverse_on_finest: bool = Field(True, description="use the reverse term on the finest level too (costs a "
                                    "distance transform per evaluation)")
    max_reverse_points: int = Field(1000, ge=10, description="image edge pixels used in the reverse term "
                                    "(subsampled evenly)")
    search_m: float = Field(4.0, ge=0, description="multi-start: the coarsest level also starts from the prior "
                            "shifted by up to this along the camera's horizontal forward and sideways axes")
    search_steps: int = Field(2, ge=0, le=4, description="shifts per side (1: -s, 0, s; 2: -s, -s/2, 0, s/2, s)")
    search_lateral: bool = Field(False, description="shift sideways too (a grid of starts; sideways is usually "
                                 "well constrained by the facades and the mask)")
    search_after_region: bool = Field(False, description="run the multi-start and the basin hopping after "
                                      "the region search too (off: its pose is inside the basin already, and "
                                      "they double the time)")
    start_renders: bool = Field(True, description="render the model at every start (half width) and at "
                                "every survivor before the finest level (full width): edge samples seen from "
                                "the pose being tried, and finest costs that compare like with like")
    search_keep: int = Field(2, ge=1, description="best coarse candidates carried through the finer levels")
    local_candidate: bool = Field(True, description="also refine the start (and the prior, where a region "
                                  "search moved away: a model that lacks buildings the photo shows pulls it "
                                  "off) on the finest level alone and keep it if its cost is the lowest; part "
                                  "of the wide search (see region_local_candidates)")
    region_local_candidates: bool | Literal["given_masks", "rivals"] = Field(
        "given_masks", description="after a region search too, the local candidates (its pose and the prior, each "
        "refined on the finest level alone) compete by cost, so that a good prior keeps its chance; "
        "'given_masks': only where the drive brings its masks, else as rivals only (with computed masks the "
        "prior's local basin wins too often, and the fixes inherit the GNSS prior's error with a small "
        "covariance); 'rivals': they never win, but a close one widens or refuses the fix (ambiguous_fix)")
    hop_m: float = Field(1.0, ge=0, description="basin hopping: the finest level restarts from the best pose "
                         "shifted by this along each camera axis (6 restarts); a lower cost wins (0 = off)")
    hop_pivot_m: float = Field(20.0, ge=0, description="... sideways/vertical hops rotate to keep the point "
                               "this far ahead fixed (0 = pure translation)")
    hop_iterations: int = Field(12, ge=1, description="LM iterations of each hop (a hop only has to show "
                                "whether it finds a lower basin)")
    hop_rounds: int = Field(2, ge=0, le=5, description="... repeated while a restart improves the cost")
    iterations: int = Field(12, ge=1, description="Levenberg-Marquardt iterations on the finest level")
    coarse_iterations: int = Field(8, ge=1, description="... and on each coarser level (per start)")
    convergence_rad: float = Field(1e-5, gt=0, description="stop a level when the rotation step is below this ...")
    convergence_m: float = Field(1e-3, gt=0, description="... and the translation step is below this")
    rerenders: int = Field(1, ge=0, le=5, description="re-render the model at the updated pose this often "
                           "(fresh visibility and edges) before the final level")
    prior_sigma_m: float = Field(10.0, gt=0, description="weak prior on the position (regularises "
                                 "unobservable directions); large = almost none")
    prior_sigma_deg: float = Field(10.0, gt=0, description="weak prior on the orientation")

    # --- gates (a jump beyond these is a failure, not a fix)
    max_jump_m: float = Field(12.0, gt=0, description="the solution may move at most this far from the prior")
    max_jump_deg: float = Field(12.0, gt=0, description="... and rotate at most this much")
    max_final_residual_px: float = Field(3.0, gt=0, description="robust RMS of the final residuals above "
                                         "this (px of the finest working level): fail 'no alignment'")
    min_inlier_fraction: float = Field(0.3, gt=0, le=1, description="fraction of samples within 3 loss scales "
                                       "at the end, below this: fail")

    # --- covariance
    sigma_px: float = Field(1.0, gt=0, description="a-priori std of one edge-distance residual (full-res px)")
    covariance_scale: Literal["aposteriori", "apriori", "max"] = Field(
        "max", description="cov = s*Qxx with s = sigma0^2 (aposteriori), 1 (apriori) or the larger of both")
    correlation_length_px: float = Field(
        1000.0, gt=0, description="errors of neighbouring edge samples are correlated (a model edge that is off "
        "is off along its whole length): the covariance is inflated by max(1, this / sample spacing), both in px "
        "of the finest working level")

    probe_m: float = Field(1.5, ge=0, description="after the search, the pose is tried this far ahead and "
                           "behind along the street (finest level): a probe that stays in a basin of its own at "
                           "a cost the covariance does not explain widens it along the street (0 = off)")
    probe_steps: int = Field(1, ge=1, description="probes at 1..probe_steps times probe_m each way: a wrong "
                             "basin further along the street than one probe reaches widens the covariance too")
    probe_iterations: int = Field(4, ge=1, description="LM iterations of each probe (it only has to show "
                                  "whether it returns to the best's basin)")
    rival_cost_ratio: float = Field(1.1, ge=1.0, description="a distinct final candidate whose cost is within "
                                    "this factor of the best one is a rival: the pose difference is added to "
                                    "the covariance (ambiguity made visible instead of a confident wrong fix)")
    ambiguous_fix: Literal["inflate", "refuse", "given_masks"] = Field(
        "given_masks", description="a weak fix (a rival farther than ambiguity_sigmas of the fix's own "
        "covariance, or with flat_probe_units > 0 a probe in a basin of its own that costs less than that "
        "more): 'inflate' widens the covariance by the rivals, 'refuse' fails the frame (the image does not "
        "tell the poses apart, and such a mixture is no Gaussian); 'given_masks': inflate where the drive "
        "gives masks, refuse where the segmentation computed them (docs/skyline.md)")
    ambiguity_sigmas: float = Field(5.0, gt=0, description="... the Mahalanobis distance of a rival beyond "
                                    "which the fix is weak")
    flat_probe_units: float = Field(0.0, ge=0, description="... a probe whose cost exceeds the fix's by less "
                                    "than this (log-likelihood units) shows a flat cost along the street "
                                    "(0 = off: a LoD2 street is flat along itself, and its probes widen the "
                                    "covariance instead)")

    probe_secant_floor: bool | Literal["computed_masks"] = Field(
        False, description="the variance along each probe in a basin of its own is at least the "
        "secant's, d^2 / (2 * its cost above the fix in log-likelihood units): the mixture's odds fall off "
        "where the cost's curvature along the street is not a Gaussian's; 'computed_masks': only where the "
        "segmentation computed the masks (off: it widens honest LoD3 fixes too, docs/skyline.md)")
    probe_floor_units: float = Field(0.5, gt=0, description="... a probe costing less than this above the fix "
                                     "counts as this much (0.5 puts it at one sigma: the cost beyond it unknown)")

    def for_computed_masks(self) -> ModelEdgesConfig:
        """These settings for a frame whose masks the segmentation computed: 'given_masks' choices resolved
        (self where there is none)."""
        update: dict = {}
        if self.region_local_candidates == "given_masks":
            update["region_local_candidates"] = "rivals"
        if self.ambiguous_fix == "given_masks":
            update["ambiguous_fix"] = "refuse"
        if self.probe_secant_floor == "computed_masks":
            update["probe_secant_floor"] = True
        if self.skyline_edges == "computed_masks":
            update["skyline_edges"] = True
        return self.model_copy(update=update) if update else self

    @field_validator("edge_kinds", "coarse_edge_kinds")
    @classmethod
    def _kinds(cls, v):
        bad = [k for k in v if k not in EDGE_KINDS]
        if bad or not v:
            raise ValueError(f"unknown edge kind {bad}; allowed: {', '.join(EDGE_KINDS)}")
        return v
