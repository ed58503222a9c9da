"""The frame loop reads and segments the next frame, and makes its matcher's image-only part, in a thread
(``run.prefetch_frames``): the records are the same as without it, and an unreadable frame is still skipped
with its reason."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from fusionloc.config import FusionlocConfig
from fusionloc.types import Reason


def _inputs(small_drive, n: int):
    from fusionloc.datasets.drive import load_drive
    from fusionloc.geometry import interpolate_poses, perturb_pose

    drive = load_drive(small_drive)
    frames = [replace(f, mask=None) for f in drive.frames[:n]]
    ref = drive.reference
    T_cam = interpolate_poses(ref.t, ref.poses, np.array([f.t for f in frames])) @ drive.T_body_cam
    priors = [perturb_pose(T, np.random.default_rng(k), 1.0, 1.0) for k, T in enumerate(T_cam)]
    return drive, frames, T_cam, priors


def test_a_prefetched_frame_gives_what_reading_it_now_gives(small_drive):
    """take() after ahead() hands back the same image, masks, segmentation and image gradients as take()
    alone."""
    from fusionloc.frame_loop import FramePrefetch

    drive, frames, _, _ = _inputs(small_drive, 2)
    cfg = FusionlocConfig()
    ahead = FramePrefetch(drive.camera, cfg.matching, enabled=True)
    now = FramePrefetch(drive.camera, cfg.matching, enabled=False)
    try:
        ahead.ahead(frames[1])
        a_img, a_mask, a_sky, a_seg, a_prep = ahead.take(frames[1])
        n_img, n_mask, n_sky, n_seg, n_prep = now.take(frames[1])
    finally:
        ahead.close()
    assert np.array_equal(a_img, n_img) and a_mask is None and n_mask is None and a_sky is None
    assert np.array_equal(a_seg(a_img).labels, n_seg(n_img).labels)
    assert a_prep.key == n_prep.key and len(a_prep.levels) == len(n_prep.levels) > 1
    for a, n in zip(a_prep.levels, n_prep.levels):
        assert np.array_equal(a.edges, n.edges) and np.array_equal(a.gx, n.gx)
    # a frame other than the one fetched ahead is read now, not mixed up with it
    other = FramePrefetch(drive.camera, cfg.matching, enabled=True)
    try:
        other.ahead(frames[1])
        img0, *_ = other.take(frames[0])
    finally:
        other.close()
    assert np.array_equal(img0, now.take(frames[0])[0])


def test_an_unreadable_next_frame_is_skipped_with_its_reason(small_drive, tmp_path):
    """The prefetch thread's read error reaches the frame it belongs to: that frame is a bad image, the
    frames before and after it are localised."""
    from fusionloc.frame_loop import GivenPriors, localize_frames

    drive, frames, T_cam, priors = _inputs(small_drive, 3)
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"not a png")
    frames[1] = replace(frames[1], image=broken)
    cfg = FusionlocConfig.model_validate({"run": {"method": "canny"}})
    recs = localize_frames(frames, GivenPriors(priors, cfg.matching), lambda: _vc(drive), drive.camera, cfg,
                           lod=3, T_true_cam=T_cam)["canny"]
    assert [r.reason_code == Reason.BAD_IMAGE for r in recs] == [False, True, False]
    assert "broken.png" in recs[1].reason


def _vc(drive):
    from fusionloc.citymodel import load_city_model
    from fusionloc.render import VirtualCamera

    return VirtualCamera(load_city_model(drive.model_path(3), lod=3, origin=drive.origin))


@pytest.mark.slow
def test_the_frame_loop_gives_the_same_records_with_and_without_prefetch(small_drive):
    """model_edges on computed masks (the shipped segmentation refined by the model): every pose and every
    outcome equal to the last bit with the prefetch thread on and off."""
    from fusionloc.frame_loop import GivenPriors, localize_frames

    drive, frames, T_cam, priors = _inputs(small_drive, 4)
    vc = _vc(drive)
    out = {}
    for on in (False, True):
        cfg = FusionlocConfig.model_validate({"run": {"method": "model_edges", "prefetch_frames": on}})
        out[on] = localize_frames(frames, GivenPriors(priors, cfg.matching), vc, drive.camera, cfg, lod=3,
                                  T_true_cam=T_cam)["model_edges"]
    for off, on in zip(out[False], out[True]):
        assert off.ok == on.ok and off.reason == on.reason
        if off.T_world_cam is not None:
            assert np.array_equal(np.asarray(off.T_world_cam), np.asarray(on.T_world_cam))


@pytest.mark.parametrize("prefetch", [False, True])
def test_the_frame_loop_segments_each_frame_once_with_the_configured_network(small_drive, monkeypatch, prefetch):
    """The masks the loop uses are the segmentation the prefetch made (not a second one of the same image), by
    the network matching.shipped_network names."""
    import fusionloc.segmentation.street as street_module
    from fusionloc.frame_loop import GivenPriors, localize_frames

    calls = []
    real = street_module.segment_image

    def counted(image, **kw):
        calls.append(kw.get("model"))
        return real(image, **kw)

    monkeypatch.setattr(street_module, "segment_image", counted)
    drive, frames, T_cam, priors = _inputs(small_drive, 3)
    cfg = FusionlocConfig.model_validate({"run": {"method": "canny", "prefetch_frames": prefetch},
                                          "matching": {"shipped_network": "cnn"}})
    recs = localize_frames(frames, GivenPriors(priors, cfg.matching), lambda: _vc(drive), drive.camera, cfg,
                           lod=3, T_true_cam=T_cam)["canny"]
    assert len(recs) == 3
    assert len(calls) == 3 and {p.name for p in calls} == {"street_cnn.onnx"}, calls


@pytest.mark.parametrize("prefetch", [False, True])
def test_the_image_gradients_are_made_once_a_frame_and_reach_the_matcher(small_drive, monkeypatch, prefetch):
    """model_edges' image-only pyramid is made once a frame (ahead, with the prefetch), not again by the matcher,
    however many heading starts search the frame."""
    import fusionloc.matching.model_edges.matcher as matcher_module
    import fusionloc.matching.model_edges.pyramid as pyramid_module
    from fusionloc.frame_loop import GivenPriors, localize_frames

    made = []
    real = pyramid_module.image_gradients

    def counted(image, full_cam, cfg):
        made.append(full_cam)
        return real(image, full_cam, cfg)

    monkeypatch.setattr(pyramid_module, "image_gradients", counted)
    monkeypatch.setattr(matcher_module, "image_gradients", counted)
    drive, frames, T_cam, priors = _inputs(small_drive, 2)
    cfg = FusionlocConfig.model_validate({"run": {"method": "model_edges", "prefetch_frames": prefetch},
                                          "matching": {"model_edges": {"region_search": False}}})

    class NoHeading(GivenPriors):  # a prior without a heading: the frame is searched from several starts
        def at(self, t, T_true_cam=None, index=-1):
            return replace(super().at(t, T_true_cam, index), heading_sigma_deg=180.0)

    recs = localize_frames(frames, NoHeading(priors, cfg.matching), _vc(drive), drive.camera, cfg, lod=3,
                           T_true_cam=T_cam)["model_edges"]
    assert len(recs) == 2 and cfg.run.heading_starts > 1
    assert len(made) == 2, made
