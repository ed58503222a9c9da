"""One frame through the map frontend: render the model at the prior, match, resect -> a MapFix and a record.

``localize_frame`` is a pure function of (image, mask, model, prior): it keeps no state between frames, so that
frames can run in a process pool.  A bad frame never raises: it comes back as ``MapFix.failed`` and a
``FrameRecord`` with ``ok`` False, a reason and its ``Reason`` code.  Only user mistakes that would fail every
frame (an unknown method name, a missing segmentation model) raise, as ConfigError / InputError.
"""

from __future__ import annotations

import logging
import math
import time
import weakref

import numpy as np

from fusionloc.errors import FusionlocError
from fusionloc.geometry import pose_error, position_cov_world
from fusionloc.matching.config import MatchingConfig
from fusionloc.matching.registry import get_matcher
from fusionloc.types import CameraModel, FrameRecord, MapFix, Reason, Trajectory
from fusionloc.types import finite_or_none as _num

log = logging.getLogger("fusionloc.frontend")

_MATCHERS: dict[tuple[str, str], object] = {}


def _matcher(method: str, cfg: MatchingConfig):
    """Matchers are cached per (method, config) so that a run builds each once."""
    key = (method, cfg.model_dump_json())
    m = _MATCHERS.get(key)
    if m is None:
        if len(_MATCHERS) > 16:
            _MATCHERS.clear()
        m = _MATCHERS[key] = get_matcher(method, cfg)  # ConfigError for an unknown name propagates
    return m


_LAST_RENDER: list = []  # [(weakref to vc, camera, pose bytes, Render)]: one entry


def _render(vc, camera: CameraModel, T: np.ndarray):
    """vc.render, remembering the last result: compare-lod runs every method on the same frame and prior, and
    the render at the prior is the same for all of them.  Only one render is kept (they are large)."""
    key = np.ascontiguousarray(T, float).tobytes()
    if _LAST_RENDER:
        ref, cam, k, r = _LAST_RENDER[0]
        if ref() is vc and cam == camera and k == key:
            return r, True
    r = vc.render(camera, T)
    try:
        _LAST_RENDER[:] = [(weakref.ref(vc), camera, key, r)]
    except TypeError:  # an object that cannot be weakly referenced: no caching
        _LAST_RENDER.clear()
    return r, False


def _check_image(image, camera: CameraModel) -> tuple[np.ndarray | None, str]:
    if not isinstance(image, np.ndarray) or image.ndim not in (2, 3) or image.size == 0:
        return None, f"image is not an (H,W,3) array (got {getattr(image, 'shape', type(image).__name__)})"
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=2)
    if image.shape[2] == 4:
        image = image[..., :3]
    if image.shape[2] != 3:
        return None, f"image has {image.shape[2]} channels, expected 3 (RGB)"
    if image.shape[:2] != (camera.height, camera.width):
        return None, (f"image is {image.shape[1]}x{image.shape[0]} but the camera is "
                      f"{camera.width}x{camera.height}")
    if image.dtype != np.uint8:
        image = np.clip(image, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(image), ""


def prepare_frame(image: np.ndarray, camera: CameraModel, method: str,
                  matching_cfg: MatchingConfig | None = None) -> object | None:
    """What ``method``'s matcher takes from ``image`` alone (``MatcherBase.prepare``), for ``localize_frame``'s
    ``prepared``: made ahead of the frame, beside the previous one.  None for an image the frontend refuses, and
    where the matcher fails on it (``localize_frame`` then meets the failure and records it)."""
    img, _ = _check_image(image, camera)
    if img is None:
        return None
    try:
        matcher = _matcher(method, matching_cfg if matching_cfg is not None else MatchingConfig())
        prepare = getattr(matcher, "prepare", None)
        return None if prepare is None else prepare(img, camera)
    except Exception:
        log.debug("matcher %s could not prepare the image", method, exc_info=True)
        return None


def localize_frame(image: np.ndarray, mask: np.ndarray | None, vc, camera: CameraModel, T_prior_cam: np.ndarray, *,
                   t: float, lod: int, method: str, matching_cfg: MatchingConfig | None = None,
                   resection_cfg=None, T_world_cam_true: np.ndarray | None = None,
                   sky: np.ndarray | None = None, refine_masks=None,
                   prepared: object | None = None) -> tuple[MapFix, FrameRecord]:
    """The map fix of one image.

    image: (H,W,3) uint8 RGB; mask: (H,W) bool building mask or None (then the ONNX model of
    ``matching_cfg.segmentation_model`` makes one, if set); sky: (H,W) bool sky mask or None (from a
    Cityscapes mask; model_edges' region search uses it); vc: VirtualCamera of the city model (local frame);
    T_prior_cam: (4,4) prior T_world_cam where the model is rendered and the resection starts;
    T_world_cam_true: the reference camera pose, for the error fields of the record;
    refine_masks: model_edges' hook that refines computed masks at its region search's pose (frame_loop);
    prepared: ``prepare_frame(image, camera, method, ...)`` of this image, made ahead (None: made here).
    Returns (MapFix, FrameRecord).
    """
    cfg = matching_cfg if matching_cfg is not None else MatchingConfig()
    matcher = _matcher(method, cfg)
    t_start = time.perf_counter()
    sec = {"render": 0.0, "match": 0.0, "resect": 0.0, "total": 0.0}
    rec: dict = {"t": float(t), "ok": False, "method": method, "lod": int(lod), "seconds": sec}
    T_prior_cam = np.asarray(T_prior_cam, float)
    if T_world_cam_true is not None:
        pe, re = pose_error(T_prior_cam, np.asarray(T_world_cam_true, float))
        rec["prior_pos_error"], rec["prior_rot_error_deg"] = _num(pe), _num(math.degrees(re))

    def fail(code: Reason, reason: str, n_corr: int = 0) -> tuple[MapFix, FrameRecord]:
        sec["total"] = time.perf_counter() - t_start
        rec.update(reason=reason, reason_code=code)
        log.debug("frame t=%.3f %s LoD%d failed: %s", t, method, lod, reason)
        return MapFix.failed(t, reason, method=method, lod=int(lod), n_correspondences=n_corr), _record(rec)

    if T_prior_cam.shape != (4, 4) or not np.all(np.isfinite(T_prior_cam)):
        return fail(Reason.BAD_PRIOR, "prior pose is not a finite 4x4 transform")
    img, why = _check_image(image, camera)
    if img is None:
        return fail(Reason.BAD_IMAGE, why)
    if mask is None and cfg.segmentation_model and cfg.mask.use:
        try:
            from fusionloc.matching.segmentation import segment_buildings

            mask = segment_buildings(img, cfg)
        except FusionlocError:  # a missing or broken model file: the user's mistake, for every frame
            raise
        except Exception as e:  # a model that cannot run on this frame
            return fail(Reason.SEGMENTATION_FAILED, f"segmentation failed: {e}")
    if mask is not None:
        mask = np.asarray(mask).astype(bool)
        if mask.shape != img.shape[:2]:
            return fail(Reason.BAD_IMAGE, f"mask is {mask.shape[1]}x{mask.shape[0]} but the image is "
                        f"{img.shape[1]}x{img.shape[0]}")

    fix = None
    T_render = T_prior_cam
    # a matcher may work on a coarser virtual image than the real one (model_edges: ~640 px wide)
    render_cam = matcher.render_camera(camera)
    n_rounds = 1 + int(cfg.rerender_rounds)
    for rnd in range(n_rounds):
        # later rounds render at the previous fix; a failure there keeps the previous fix
        t0 = time.perf_counter()
        try:
            # the render at the prior is remembered; later rounds' renders are used once.  A matcher that
            # renders its own views (defers_render) gets one cast only if it looks at it.
            deferred = rnd == 0 and matcher.defers_render
            if deferred:
                from fusionloc.render.camera import DeferredRender  # (open3d: imported only where a model is)

                render, cached = DeferredRender(vc, render_cam, T_render), False
            else:
                render, cached = _render(vc, render_cam, T_render) if rnd == 0 else \
                    (vc.render(render_cam, T_render), False)
            if cached:
                rec["render_cached"] = True  # seconds.render then excludes the first ray cast
        except Exception as e:
            sec["render"] += time.perf_counter() - t0
            if fix is None:
                return fail(Reason.RENDER_FAILED, f"render failed: {e}")
            break
        t1 = time.perf_counter()
        sec["render"] += t1 - t0
        if not deferred and not render.hit.any():
            if fix is None:
                return fail(Reason.NOT_IN_VIEW, "the model is not in view at the prior pose")
            break
        try:
            sky_ok = sky is not None and sky.shape == img.shape[:2]
            later = {"refine_masks": refine_masks} if refine_masks is not None and rnd == 0 else {}
            if prepared is not None:
                later["prepared"] = prepared
            res = matcher.match(img, mask, render, vc, sky=np.asarray(sky, bool) if sky_ok else None, **later)
        except Exception as e:
            sec["match"] += time.perf_counter() - t1
            log.debug("matcher %s raised", method, exc_info=True)
            if fix is None:
                return fail(Reason.MATCHER_ERROR, f"matcher error: {type(e).__name__}: {e}")
            break
        t2 = time.perf_counter()
        sec["match"] += t2 - t1
        if deferred:
            rec["prior_render_cast"] = render.was_cast  # its time is then part of seconds.match
        corr = res.correspondences
        counts = dict(n_features=int(corr.n_features), n_matched=int(corr.n_matched),
                      n_off_model=int(corr.n_off_model), n_correspondences=len(corr))
        info = {k: v for k, v in (res.info or {}).items() if k != "method"}
        if fix is None:
            rec.update(counts)
            if info:
                rec["match_info"] = info

        if res.fix is not None:  # the matcher estimated the pose itself (model_edges): no re-render
            T = np.asarray(res.fix.T_world_cam, float)
            if not np.all(np.isfinite(T)):
                return fail(Reason.MATCHER_FAILED, "matcher returned no pose", len(corr))
            fix = MapFix(t=t, T_world_cam=T, cov=np.asarray(res.fix.cov, float), ok=True, method=method,
                         lod=int(lod), n_correspondences=len(corr), n_inliers=int(res.fix.n_inliers),
                         residual_rms_px=float(res.fix.residual_rms_px), sigma0=float(res.fix.sigma0),
                         iterations=int(res.fix.iterations))
            rec["rounds"] = 1
            break
        if not res.ok or len(corr) == 0:
            if fix is None:
                code = Reason.NO_CORRESPONDENCES if res.ok else Reason.MATCHER_FAILED
                return fail(code, res.reason or "no correspondences", len(corr))
            break
        try:
            from fusionloc.resection import resect

            new = resect(corr, camera, T_render, resection_cfg, t=t, method=method, lod=int(lod))
        except Exception as e:  # resect promises not to raise; a frame loop must survive if it does
            sec["resect"] += time.perf_counter() - t2
            log.debug("resection raised", exc_info=True)
            if fix is None:
                return fail(Reason.RESECTION_FAILED, f"resection error: {type(e).__name__}: {e}", len(corr))
            break
        sec["resect"] += time.perf_counter() - t2
        if not new.ok:
            if fix is None:
                return fail(Reason.RESECTION_FAILED, new.reason or "resection failed", len(corr))
            break
        fix = new
        rec.update(counts)
        if info:
            rec["match_info"] = info
        rec["rounds"] = rnd + 1
        T_render = fix.T_world_cam

    rec.update(ok=True, n_inliers=int(fix.n_inliers), residual_rms_px=_num(fix.residual_rms_px),
               sigma0=_num(fix.sigma0), iterations=int(fix.iterations), T_world_cam=np.asarray(fix.T_world_cam, float),
               cov=np.asarray(fix.cov, float) if np.all(np.isfinite(fix.cov)) else None)
    if np.all(np.isfinite(fix.cov)):
        cp = position_cov_world(fix.T_world_cam, fix.cov)
        rec["sigma_pos"] = tuple(_num(s) for s in np.sqrt(np.clip(np.diag(cp), 0, None)))
        rec["sigma_rot_deg"] = tuple(_num(math.degrees(s)) for s in np.sqrt(np.clip(np.diag(fix.cov)[:3], 0, None)))
    if T_world_cam_true is not None:
        pe, re = pose_error(fix.T_world_cam, np.asarray(T_world_cam_true, float))
        rec["pos_error"], rec["rot_error_deg"] = _num(pe), _num(math.degrees(re))
    sec["total"] = time.perf_counter() - t_start
    return fix, _record(rec)


def _record(rec: dict) -> FrameRecord:
    return FrameRecord(**rec)


def with_reference_errors(records: list[FrameRecord], reference_cam: Trajectory) -> list[FrameRecord]:
    """The records with each fix's horizontal error and its split along the reference camera's direction of
    travel and across it (left positive); ``reference_cam``: the reference camera poses at the records' times."""
    from dataclasses import replace

    from fusionloc.evaluation import per_frame_errors

    poses = np.array([r.T_world_cam if r.T_world_cam is not None else np.full((4, 4), np.nan) for r in records])
    err = per_frame_errors(Trajectory(reference_cam.t, poses), reference_cam)
    return [replace(r, h_error=_num(h), along_error=_num(a), cross_error=_num(c)) if r.ok else r
            for r, h, a, c in zip(records, err["h"], err["along"], err["cross"])]
