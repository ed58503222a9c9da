"""Computed masks refined at the region search's pose (``computed_masks_refined_at = "region_pose"``): the
frame loop hands model_edges the unrefined masks and a refinement, the matcher refines them where its region
search ended, not at the prior."""

from __future__ import annotations

from collections import Counter
from dataclasses import replace

import numpy as np
import pytest
from test_segmentation_refine import _corrupted, _iou, _scene, network_says

from fusionloc.geometry import perturb_pose
from fusionloc.matching.config import MatchingConfig
from fusionloc.segmentation.frames import PriorView, frame_masks_refined_later
from fusionloc.segmentation.labels import BUILDING


def test_the_later_refinement_follows_the_pose_it_is_given(monkeypatch):
    """Refined at the true pose the building mask is closer to the truth than refined at a prior 3 m / 3 deg
    off; given masks get no refinement."""
    img, truth, vc, cam, T = _scene(1)
    network_says(monkeypatch, _corrupted(truth))
    T_prior = perturb_pose(T, np.random.default_rng(2), 3.0, 3.0)
    counts: Counter = Counter()
    view = PriorView(vc, cam, T_prior, 3.0, np.deg2rad(3.0))
    building, sky, refine = frame_masks_refined_later(img, None, None, MatchingConfig(), counts, view,
                                                      1.0, np.deg2rad(1.0))
    assert refine is not None and counts == Counter({"shipped, refined later": 1})
    at_truth, _ = refine(T)
    at_prior, _ = refine(T_prior)
    assert _iou(at_truth, truth == BUILDING) > _iou(at_prior, truth == BUILDING) + 0.05
    given = truth == BUILDING
    m, _, none = frame_masks_refined_later(img, given, None, MatchingConfig(), counts, view, 1.0, 0.02)
    assert none is None and m is given and counts["files"] == 1


@pytest.mark.slow
def test_the_frame_loop_refines_computed_masks_at_the_region_pose(small_drive):
    """Through localize_frames on a drive without masks: with the switch on the matcher's masks were refined
    at a pose away from the prior (its region search's); off, no later refinement happens."""
    from fusionloc.citymodel import load_city_model
    from fusionloc.config import FusionlocConfig
    from fusionloc.datasets.drive import load_drive
    from fusionloc.frame_loop import GivenPriors, localize_frames
    from fusionloc.geometry import interpolate_poses
    from fusionloc.render import VirtualCamera

    drive = load_drive(small_drive)
    frames = [replace(f, mask=None) for f in drive.frames[:1]]
    ref = drive.reference
    T_cam = interpolate_poses(ref.t, ref.poses, np.array([f.t for f in frames])) @ drive.T_body_cam
    vc = VirtualCamera(load_city_model(drive.model_path(3), lod=3, origin=drive.origin))
    priors = [perturb_pose(T_cam[0], np.random.default_rng(5), 4.0, 4.0)]
    offsets = {}
    for order in ("prior", "region_pose"):
        cfg = FusionlocConfig.model_validate({"run": {"method": "model_edges"},
                                              "matching": {"model_edges": {"computed_masks_refined_at": order}}})
        rec = localize_frames(frames, GivenPriors(priors, cfg.matching), vc, drive.camera, cfg, lod=3,
                              T_true_cam=T_cam)["model_edges"][0]
        offsets[order] = rec.match_info.get("masks_refined_offset_m")
    assert offsets["prior"] is None
    assert offsets["region_pose"] is not None and offsets["region_pose"] > 0.1, offsets
