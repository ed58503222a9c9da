"""localize_frame: render at the prior, match, resect; bad frames come back as failed MapFix with a reason."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from _scene import frame_scene  # noqa: E402

from fusionloc.errors import ConfigError
from fusionloc.frontend import localize_frame
from fusionloc.geometry import make_T, se3_exp
from fusionloc.matching import MatchResult, register_matcher
from fusionloc.matching.features import empty_correspondences
from fusionloc.matching.registry import MatcherBase, MatcherFix
from fusionloc.types import FrameRecord, Reason

KEYS = {"ok", "reason", "method", "lod", "n_features", "n_matched", "n_off_model", "n_correspondences", "n_inliers",
        "residual_rms_px", "sigma_pos", "sigma_rot_deg", "pos_error", "rot_error_deg", "seconds"}


@pytest.fixture(scope="module")
def scene():
    return frame_scene()


@pytest.mark.parametrize("method", ["sobel", "mask_canny"])
def test_good_frame(scene, method):
    s = scene
    fix, rec = localize_frame(s["img"], s["mask"], s["vc"], s["cam"], s["T_prior"], t=1.5, lod=3, method=method,
                              T_world_cam_true=s["T"])
    assert KEYS <= set(rec.to_json()) and set(rec.seconds) == {"render", "match", "resect", "total"}
    assert FrameRecord.from_json(json.loads(json.dumps(rec.to_json()))).to_json() == rec.to_json()
    assert rec.reason_code is Reason.OK and np.allclose(rec.fix().T_world_cam, fix.T_world_cam)
    assert fix.ok and rec.ok and fix.t == 1.5 and fix.lod == 3 and fix.method == method
    assert rec.prior_pos_error > 0.8
    assert rec.pos_error < 0.3 and rec.rot_error_deg < 0.3  # from ~0.85 m / 1 deg off
    assert rec.n_inliers >= 20 and rec.n_correspondences >= rec.n_inliers
    assert len(rec.sigma_pos) == 3 and all(0 < x < 0.5 for x in rec.sigma_pos)
    assert rec.seconds["total"] >= rec.seconds["match"] > 0


def test_black_image_fails_with_reason(scene):
    s = scene
    fix, rec = localize_frame(np.zeros_like(s["img"]), None, s["vc"], s["cam"], s["T_prior"], t=0.0, lod=2,
                              method="corresponding", T_world_cam_true=s["T"])
    assert not fix.ok and fix.reason and rec.reason == fix.reason and not rec.ok
    assert np.isnan(fix.T_world_cam).all() and rec.pos_error is None
    assert rec.reason_code is not Reason.OK
    json.dumps(rec.to_json())


@pytest.mark.parametrize("bad", ["size", "mask", "prior", "sky", "no_mask"])
def test_bad_inputs_fail_not_raise(scene, bad):
    s = scene
    img, mask, T_prior, method = s["img"], s["mask"], s["T_prior"], "mask"
    if bad == "size":
        img = img[:-1]
    elif bad == "mask":
        mask = mask[:, :-2]
    elif bad == "prior":
        T_prior = np.full((4, 4), np.nan)
    elif bad == "sky":  # looking straight up: no model in view
        T_prior = make_T(np.diag([1.0, -1.0, -1.0]), np.array([5.0, 0.0, 100.0]))
    elif bad == "no_mask":
        mask = None
    fix, rec = localize_frame(img, mask, s["vc"], s["cam"], T_prior, t=0.0, lod=2, method=method)
    assert not fix.ok and rec.reason, bad


def test_unknown_method_is_a_config_error(scene):
    s = scene
    with pytest.raises(ConfigError):
        localize_frame(s["img"], None, s["vc"], s["cam"], s["T_prior"], t=0.0, lod=2, method="nope")


class _PoseMatcher(MatcherBase):
    """A matcher that returns a pose itself (like model_edges), or raises when told to."""

    def __init__(self, cfg):
        self.cfg = cfg

    def match(self, image, mask, render, vc, sky=None):
        if image.mean() < 1:
            raise RuntimeError("boom")
        T = render.T_world_cam @ se3_exp(np.array([0, 0, 0, 0.1, 0, 0]))
        return MatchResult(empty_correspondences("_test_pose"), MatcherFix(T, np.eye(6) * 1e-4, n_inliers=42))


@pytest.fixture
def pose_matcher():
    from fusionloc.matching.registry import MATCHERS

    register_matcher("_test_pose")(_PoseMatcher)
    yield
    MATCHERS.pop("_test_pose", None)


def test_matcher_pose_and_matcher_exception(scene, pose_matcher):
    s = scene
    fix, rec = localize_frame(s["img"], None, s["vc"], s["cam"], s["T_prior"], t=0.0, lod=3, method="_test_pose")
    assert fix.ok and rec.n_inliers == 42
    assert np.allclose(fix.T_world_cam[:3, 3], (s["T_prior"] @ se3_exp(np.r_[0, 0, 0, 0.1, 0, 0]))[:3, 3])
    assert np.allclose(rec.sigma_pos, [0.01] * 3)
    fix, rec = localize_frame(np.zeros_like(s["img"]), None, s["vc"], s["cam"], s["T_prior"], t=0.0, lod=3,
                              method="_test_pose")
    assert not fix.ok and "boom" in rec.reason


def test_mask_from_onnx_segmentation(scene, tmp_path):
    """Without a mask file the frontend asks the ONNX model of the config for one (a mask method then runs)."""
    from test_matching_masks import _tiny_model

    from fusionloc.matching.config import MatchingConfig

    s = scene
    img = s["img"].copy()
    img[..., 0] = np.where(s["mask"], 230, 0)  # the tiny model calls red pixels buildings
    cfg = MatchingConfig(segmentation_model=str(_tiny_model(tmp_path / "seg.onnx")), segmentation_normalize="unit")
    fix, rec = localize_frame(img, None, s["vc"], s["cam"], s["T_prior"], t=0.0, lod=3, method="mask",
                              matching_cfg=cfg)
    assert rec.n_correspondences > 0, rec.reason
    cfg_bad = MatchingConfig(segmentation_model=str(tmp_path / "missing.onnx"))
    with pytest.raises(ConfigError, match="missing.onnx"):  # a user mistake, not a bad frame
        localize_frame(img, None, s["vc"], s["cam"], s["T_prior"], t=0.0, lod=3, method="mask", matching_cfg=cfg_bad)


def test_repeat_is_identical(scene):
    """A frame run twice (the second time from the remembered render) gives the same fix."""
    s = scene
    args = (s["img"], s["mask"], s["vc"], s["cam"], s["T_prior"])
    f1, r1 = localize_frame(*args, t=0.0, lod=3, method="canny")
    f2, r2 = localize_frame(*args, t=0.0, lod=3, method="canny")
    assert r2.render_cached and f1.ok == f2.ok
    assert np.array_equal(f1.T_world_cam, f2.T_world_cam)


def test_deferred_render_casts_once_when_read(scene):
    """DeferredRender knows its camera and pose without a cast, casts on the first read of an image, and then
    holds what vc.render gives."""
    from fusionloc.render import DeferredRender

    s = scene
    d = DeferredRender(s["vc"], s["cam"], s["T_prior"])
    assert d.camera == s["cam"] and np.array_equal(d.T_world_cam, s["T_prior"]) and not d.was_cast
    direct = s["vc"].render(s["cam"], s["T_prior"])
    np.testing.assert_array_equal(d.hit, direct.hit)
    assert d.was_cast
    np.testing.assert_array_equal(d.depth, direct.depth)


def test_model_edges_frame_defers_the_prior_render(scene):
    """model_edges renders its own views: the frontend hands it the prior's render uncast, records whether it
    was read, and the fix is as good as ever."""
    s = scene
    fix, rec = localize_frame(s["img"], s["mask"], s["vc"], s["cam"], s["T_prior"], t=0.0, lod=3,
                              method="model_edges", T_world_cam_true=s["T"])
    assert fix.ok and rec.pos_error < 0.3 and rec.rot_error_deg < 0.3
    assert isinstance(rec.prior_render_cast, bool)
    assert localize_frame(s["img"], s["mask"], s["vc"], s["cam"], s["T_prior"], t=0.0,
                          lod=3, method="sobel")[1].prior_render_cast is None


def test_computed_masks_leave_the_given_masks_choices_off():
    """region_local_candidates = 'given_masks' holds for drives that bring masks; frames the segmentation
    masked keep them as rivals only and refuse ambiguous fixes, and an explicit choice is kept."""
    from fusionloc.frame_loop import without_given_masks
    from fusionloc.matching.config import MatchingConfig

    m = MatchingConfig()
    assert m.model_edges.region_local_candidates == "given_masks"
    assert without_given_masks(m).model_edges.region_local_candidates == "rivals"
    assert without_given_masks(m).model_edges.ambiguous_fix == "refuse"
    forced = m.model_copy(update={"model_edges": m.model_edges.model_copy(update={"region_local_candidates": True})})
    assert without_given_masks(forced).model_edges.region_local_candidates is True
