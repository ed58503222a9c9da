"""Tunables of the matchers: ORB, descriptor matching, geometric verification, edge filters, masks.

``MatchingConfig.preset("paper")`` gives the settings that reproduce the paper's plain methods (no RANSAC on the
2D-2D matches); the default adds geometric verification, which the paper lacked.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from fusionloc.matching.model_edges.config import ModelEdgesConfig


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class OrbConfig(_Strict):
    """OpenCV ORB detector/descriptor (cv2.ORB_create)."""

    n_features: int = Field(2000, ge=10, description="most keypoints kept per image")
    scale_factor: float = Field(1.2, gt=1.0, le=2.0, description="pyramid decimation ratio")
    n_levels: int = Field(8, ge=1, le=16, description="pyramid levels")
    fast_threshold: int = Field(10, ge=1, le=255, description="FAST corner threshold (grey levels)")
    edge_threshold: int = Field(15, ge=1, description="border (px) where no keypoints are found; also the "
                                "descriptor patch size")


class DescriptorMatchConfig(_Strict):
    """Hamming matching of ORB descriptors between the real and the virtual image."""

    ratio: float | None = Field(0.85, gt=0, le=1, description="Lowe's ratio test (best/second best distance); "
                                "None switches it off")
    cross_check: bool = Field(True, description="keep a match only if it is mutual best in both directions")
    max_distance: int = Field(100, ge=0, le=256, description="largest Hamming distance accepted (bits)")
    max_matches: int = Field(500, ge=1, description="keep at most this many matches (lowest distance first)")
    max_pixel_distance: float | None = Field(
        None, gt=0, description="drop matches whose real and virtual pixels are further apart than this (px); "
        "the virtual image is rendered at the prior, so true matches lie near each other. None: off "
        "(the paper has no such gate)")


class GeometricVerificationConfig(_Strict):
    """RANSAC on the 2D-2D matches (the paper has none)."""

    enabled: bool = True
    model: Literal["fundamental", "homography"] = Field(
        "fundamental", description="fundamental: general scene; homography: one dominant plane")
    threshold_px: float = Field(3.0, gt=0, description="RANSAC inlier threshold (px)")
    confidence: float = Field(0.999, gt=0, lt=1)
    max_iterations: int = Field(2000, ge=1)
    min_matches: int = Field(8, ge=4, description="fewer matches than this: verification skipped, matches kept")


class EdgeFilterConfig(_Strict):
    """Sobel and Canny feature images (the paper's methods 3-4 and 6-7)."""

    blur_ksize: int = Field(3, ge=1, description="Gaussian blur kernel (odd px) before the filters; 1 = none")
    sobel_ksize: int = Field(3, ge=1, le=7, description="Sobel aperture (1, 3, 5 or 7)")
    canny_low: float = Field(50.0, ge=0, description="Canny hysteresis low threshold (grey levels)")
    canny_high: float = Field(150.0, ge=0, description="Canny hysteresis high threshold (grey levels)")
    dilate_px: int = Field(1, ge=0, description="dilate the Canny edges by this radius so ORB finds corners on them")


class FeatureImageConfig(_Strict):
    """The paper's 'feature images': an abstract image that is constant except at the keypoints found in the
    image itself; its pixels there take a value from the keypoint (response or angle)."""

    background: int = Field(0, ge=0, le=255)
    value: Literal["constant", "response", "angle"] = Field(
        "angle", description="what the keypoint pixels encode: a constant, the response or the orientation")
    radius_px: int = Field(3, ge=0, description="keypoints are drawn as discs of this radius")


class MaskConfig(_Strict):
    """Building masks of the real image (from files, the drive, or the ONNX segmentation plug-in)."""

    use: bool = Field(True, description="mask methods require a mask; without one they fail the frame")
    dilate_px: int = Field(2, ge=0, description="grow the mask by this radius so building outlines stay in")
    virtual_from_render: bool = Field(True, description="the virtual image's mask is the rendered building "
                                      "mask (pixels that hit the model)")


class MatchingConfig(_Strict):
    """Settings of every matcher (each reads its part)."""

    orb: OrbConfig = OrbConfig()
    descriptor: DescriptorMatchConfig = DescriptorMatchConfig()
    verification: GeometricVerificationConfig = GeometricVerificationConfig()
    edges: EdgeFilterConfig = EdgeFilterConfig()
    feature_image: FeatureImageConfig = FeatureImageConfig()
    mask: MaskConfig = MaskConfig()
    openings_shade: float = Field(
        0.35, ge=0, le=1, description="the virtual image's windows and doors (LoD3 semantics) are darkened by this "
        "factor: glass is darker than walls in photos, and openings flush with the wall have the wall's normal, so "
        "the paper's |normal| image alone does not show them. 1 = the paper's image")
    rerender_rounds: int = Field(
        1, ge=0, le=5, description="correspondence matchers: after a successful resection, render the model again "
        "at the fix and match + resect again this often (a prior metres off makes the virtual image differ from "
        "the real one; at the fix they agree and matching is easier). 0 = the paper (one render at the prior)")
    drop_classes: list[int] = Field(
        default_factory=list, description="SurfaceClass values whose lifted points are dropped (e.g. [2] roofs)")
    segmentation_model: str = Field("", description="ONNX model that segments buildings in the real image; "
                                    "empty: masks from files / the drive, else the shipped segmentation")
    shipped_segmentation: bool = Field(True, description="frames without mask files or segmentation_model get "
                                       "their building and sky masks from fusionloc's own street segmentation")
    shipped_network: Literal["per_pixel", "cnn"] = Field(
        "per_pixel", description="which shipped segmentation: the per-pixel model (street.onnx) or the small CNN "
        "(street_cnn.onnx: far better on real photos, weaker on the simulator's rendered streets, where its "
        "fixes end further off; docs/segmentation.md)")
    refine_band: Literal["largest_axis", "per_axis"] = Field(
        "largest_axis", description="the uncertain band of the model-guided refinement of computed masks: from "
        "the prior's largest rotation sigma, or from its rotation covariance per axis (a yaw error leaves the "
        "horizon and level outlines in place; docs/route3_nomask.md)")
    refine_max_band_share: float = Field(
        1.0, gt=0, le=1, description="no model-guided refinement where its uncertain band covers more of the "
        "image than this (1: refine whatever the band): at a poor prior the render vouches for fewer pixels than "
        "the labels seed; the masks are then the network's, which helped Route 3's and hurt the canyon's fixes "
        "(docs/segmentation.md)")
    refine_vegetation_on_wall: bool = Field(
        False, description="in the refinement's uncertain band the labels' vegetation where the render shows a "
        "wall is probable building (the shipped network calls grey stone facades foliage; docs/route3_nomask.md)")
    refine_open_sky_band_share: float = Field(
        1.0, gt=0, le=1, description="where the refinement's band covers more of the image than this, it adds "
        "sky only where the photo is smooth all around (1: never): a poor prior's walls stand off the photo's, "
        "and GrabCut takes pale facades for sky (docs/route3_nomask.md)")
    segmentation_building_class: int = Field(2, ge=0, description="output channel of the building class "
                                             "(2 in the Cityscapes label order)")
    segmentation_input_size: tuple[int, int] | None = Field(
        None, description="(width, height) the ONNX model expects; None: the image size")
    segmentation_normalize: Literal["imagenet", "unit", "none"] = Field(
        "imagenet", description="input scaling: imagenet = (rgb/255 - mean) / std with the ImageNet mean and std "
        "(SegFormer, DeepLab); unit = rgb/255; none = raw 0-255")
    model_edges: ModelEdgesConfig = ModelEdgesConfig()

    @classmethod
    def preset(cls, name: str) -> MatchingConfig:
        """Named presets: 'default' (RANSAC verification, one re-render, shaded openings) and 'paper' (plain
        methods: no verification, one render at the prior, the |normal| image)."""
        from fusionloc.errors import ConfigError

        if name == "default":
            return cls()
        if name == "paper":
            return cls(verification=GeometricVerificationConfig(enabled=False), rerender_rounds=0,
                       openings_shade=1.0)
        raise ConfigError(f"unknown matching preset {name!r}; allowed: default, paper")
