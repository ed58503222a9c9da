"""The paper's seven matching methods (Sec. 3.2 and 4.1 of the seed paper), implemented as its text describes them.

Every method turns the real image and the virtual image (the model's |normal| colouring at the prior pose) into a
pair of images of the same kind, finds ORB keypoints in both, matches their descriptors (ratio test, cross-check,
optionally RANSAC on the 2D-2D matches) and lifts each matched *virtual* pixel to the world through the render:

=================  ===================================================================================
corresponding      the real image against the virtual image directly ("image pairs of different types")
feature_images     both images reduced to "feature images": constant except at the keypoints ORB finds in
                   the image itself; those abstract images are matched with ORB again
sobel              Sobel gradient magnitude of both images
canny              Canny edges of both images
mask               the real image with everything but buildings blacked out (building mask from
                   segmentation) against the virtual image, whose sky is black already
mask_sobel         Sobel of the masked real image against Sobel of the virtual image
mask_canny         Canny of the masked real image against Canny of the virtual image
=================  ===================================================================================

Fixed against the reference implementation: observations are the real image's pixels (not the virtual ones), the
barycentric lift is the right one, pixels off the model are dropped and counted.  The ``paper`` preset of
:class:`~fusionloc.matching.config.MatchingConfig` switches the geometric verification off.
"""

from __future__ import annotations

import time

import numpy as np

from fusionloc.matching import features as F
from fusionloc.matching.config import MatchingConfig
from fusionloc.matching.registry import MatcherBase, MatchResult, register_matcher
from fusionloc.types import Correspondences, SurfaceClass

#: classes darkened in the virtual image (``MatchingConfig.openings_shade``)
OPENING_CLASSES = (int(SurfaceClass.WINDOW), int(SurfaceClass.DOOR))


class PaperMatcher(MatcherBase):
    """Shared pipeline; subclasses only say which pair of images is matched (``feature_pair``)."""

    name = "paper"
    needs_mask = False

    def __init__(self, cfg: MatchingConfig | None = None):
        self.cfg = cfg if cfg is not None else MatchingConfig()
        self.orb = F.make_orb(self.cfg.orb)

    # -- what a method matches
    def feature_pair(self, real: np.ndarray, mask: np.ndarray | None, virtual: np.ndarray,
                     virtual_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def _masked_real(self, real: np.ndarray, mask: np.ndarray) -> np.ndarray:
        return F.apply_mask(real, mask, self.cfg.mask.dilate_px)

    def _masked_virtual(self, virtual: np.ndarray, virtual_mask: np.ndarray) -> np.ndarray:
        return F.apply_mask(virtual, virtual_mask) if self.cfg.mask.virtual_from_render else virtual

    def virtual_image(self, render) -> np.ndarray:
        """The paper's |normal| colouring, with windows and doors darkened by ``openings_shade`` (LoD3)."""
        from fusionloc.render.images import normal_image

        img = normal_image(render)
        shade = self.cfg.openings_shade
        if shade < 1.0:
            op = np.isin(render.surface_class, OPENING_CLASSES)
            if op.any():
                img = img.copy()
                img[op] = (img[op].astype(np.float32) * shade).astype(np.uint8)
        return img

    # -- the common part
    def match(self, image: np.ndarray, mask: np.ndarray | None, render, vc=None,
              sky: np.ndarray | None = None) -> MatchResult:
        """The paper's method on one image (the sky mask is not used: the paper's methods know buildings only)."""
        from fusionloc.render.images import building_mask

        t0 = time.perf_counter()
        info: dict = {"method": self.name}
        if self.needs_mask and (mask is None or not self.cfg.mask.use):
            return MatchResult(F.empty_correspondences(self.name), reason="no building mask for a mask method",
                               info=info)
        if mask is not None and np.asarray(mask).shape != image.shape[:2]:
            return MatchResult(F.empty_correspondences(self.name), info=info,
                               reason=f"mask shape {np.asarray(mask).shape} differs from image {image.shape[:2]}")
        virtual = self.virtual_image(render)
        vmask = building_mask(render)
        img_r, img_v = self.feature_pair(image, mask, virtual, vmask)
        t1 = time.perf_counter()
        uv_r, d_r = F.detect(self.orb, img_r)
        uv_v, d_v = F.detect(self.orb, img_v)
        pairs = F.match_descriptors(d_r, d_v, self.cfg.descriptor, uv_r, uv_v)
        ur, uvv = uv_r[pairs[:, 0]], uv_v[pairs[:, 1]]
        info.update(n_keypoints_real=len(uv_r), n_keypoints_virtual=len(uv_v), n_descriptor_matches=len(pairs))
        inl = F.verify(ur, uvv, self.cfg.verification)
        ur, uvv = ur[inl], uvv[inl]
        n_matched = len(ur)
        info["n_verified"] = n_matched
        t2 = time.perf_counter()
        lifted = F.lift_pixels(uvv, render, vc)
        keep = lifted.on_model.copy()
        n_off = int((~lifted.on_model).sum())
        if self.cfg.drop_classes:
            dropped = keep & np.isin(lifted.surface_class, self.cfg.drop_classes)
            info["n_dropped_class"] = int(dropped.sum())
            keep &= ~dropped
        corr = Correspondences(uv=ur[keep], xyz=lifted.xyz[keep], surface_class=lifted.surface_class[keep],
                               method=self.name, n_features=len(uv_r), n_matched=n_matched, n_off_model=n_off,
                               uv_virtual=uvv[keep])
        t3 = time.perf_counter()
        info["seconds"] = {"images": t1 - t0, "orb_match": t2 - t1, "lift": t3 - t2}
        reason = "" if len(corr) else ("no matches" if n_matched == 0 else "no match on the model")
        return MatchResult(corr, reason=reason, info=info)


@register_matcher("corresponding")
class CorrespondingMatcher(PaperMatcher):
    """Real image against the virtual normal image."""

    def feature_pair(self, real, mask, virtual, virtual_mask):
        return real, virtual


@register_matcher("feature_images")
class FeatureImagesMatcher(PaperMatcher):
    """Both images reduced to their own ORB keypoints, then matched."""

    def feature_pair(self, real, mask, virtual, virtual_mask):
        fi = self.cfg.feature_image
        return F.feature_image(real, self.orb, fi), F.feature_image(virtual, self.orb, fi)


@register_matcher("sobel")
class SobelMatcher(PaperMatcher):
    def feature_pair(self, real, mask, virtual, virtual_mask):
        e = self.cfg.edges
        return F.sobel_image(real, e), F.sobel_image(virtual, e)


@register_matcher("canny")
class CannyMatcher(PaperMatcher):
    def feature_pair(self, real, mask, virtual, virtual_mask):
        e = self.cfg.edges
        return F.canny_image(real, e), F.canny_image(virtual, e)


@register_matcher("mask")
class MaskMatcher(PaperMatcher):
    """Only the buildings of the real image (segmentation mask) against the virtual image."""

    needs_mask = True

    def feature_pair(self, real, mask, virtual, virtual_mask):
        return self._masked_real(real, mask), self._masked_virtual(virtual, virtual_mask)


@register_matcher("mask_sobel")
class MaskSobelMatcher(PaperMatcher):
    needs_mask = True

    def feature_pair(self, real, mask, virtual, virtual_mask):
        e = self.cfg.edges
        return (F.sobel_image(self._masked_real(real, mask), e),
                F.sobel_image(self._masked_virtual(virtual, virtual_mask), e))


@register_matcher("mask_canny")
class MaskCannyMatcher(PaperMatcher):
    needs_mask = True

    def feature_pair(self, real, mask, virtual, virtual_mask):
        e = self.cfg.edges
        return (F.canny_image(self._masked_real(real, mask), e),
                F.canny_image(self._masked_virtual(virtual, virtual_mask), e))
