"""The matcher protocol: what a matcher declares, and what a MatchResult carries."""

from __future__ import annotations

import numpy as np
import pytest

from fusionloc.matching import get_matcher
from fusionloc.matching.features import empty_correspondences
from fusionloc.matching.registry import MATCHERS, Matcher, MatcherBase, MatcherFix, MatchResult, register_matcher
from fusionloc.types import CameraModel


def test_a_matcher_without_the_protocol_is_refused_at_registration():
    class Bare:
        def match(self, image, mask, render, vc, sky=None):
            raise AssertionError

    with pytest.raises(TypeError, match="render_camera"):
        register_matcher("_bare")(Bare)
    assert "_bare" not in MATCHERS


def test_builtin_matchers_declare_their_render():
    cam = CameraModel(1232, 1028, 980.0, 980.0, 615.5, 513.5)
    edges, sobel = get_matcher("model_edges"), get_matcher("sobel")
    assert isinstance(edges, Matcher) and isinstance(sobel, Matcher)
    assert edges.defers_render and edges.render_camera(cam).width == 640
    assert not sobel.defers_render and sobel.render_camera(cam) == cam
    assert isinstance(MatcherBase(), Matcher) is False  # no match(): not a matcher on its own


def test_match_result_carries_the_fix_or_the_reason():
    fix = MatcherFix(np.eye(4), np.eye(6) * 0.01, n_inliers=50, residual_rms_px=0.8)
    ok = MatchResult(empty_correspondences("x"), fix=fix)
    assert ok.ok and ok.T_world_cam is fix.T_world_cam and ok.cov is fix.cov
    failed = MatchResult(empty_correspondences("x"), reason="too few image edges")
    assert not failed.ok and failed.T_world_cam is None and failed.cov is None
    with pytest.raises(ValueError):
        MatchResult(empty_correspondences("x"), fix=fix, reason="both")
