"""The one loop over a drive's frames: inputs at the working size, the prior, the frontend, the record.

``run`` (causal prior, cache, recording), ``compare-lod`` (every matcher from the same given priors) and the
benchmarks (given priors) all go through ``localize_frames``; what differs is the prior source and the hooks.
"""

from __future__ import annotations

import functools
import logging
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np

from fusionloc.errors import FusionlocError
from fusionloc.prior import NO_HEADING_YET, Prior
from fusionloc.types import CameraModel, FrameRecord, MapFix, Reason

if TYPE_CHECKING:
    from fusionloc.config import FusionlocConfig
    from fusionloc.datasets.drive import Frame
    from fusionloc.matching.config import MatchingConfig

log = logging.getLogger("fusionloc.frame_loop")


class PriorSource(Protocol):
    """Where each frame's prior comes from; a causal source also learns from the frames before."""

    def at(self, t: float, T_true_cam: np.ndarray | None = None, index: int = -1) -> Prior: ...

    def add_map_fix(self, fix: MapFix) -> None: ...


class GivenPriors:
    """One prior per frame fixed in advance (the reference perturbed, a GNSS-only trajectory): the benchmarks'
    and compare-lod's source.  T_world_cam: (N,4,4); matching: one config, or one per frame."""

    def __init__(self, T_world_cam: Sequence[np.ndarray], matching: MatchingConfig | Sequence[MatchingConfig],
                 source: str = "given"):
        self.T = [np.asarray(T, float) for T in T_world_cam]
        self.matching = list(matching) if isinstance(matching, (list, tuple)) else [matching] * len(self.T)
        self.source = source

    def at(self, t: float, T_true_cam: np.ndarray | None = None, index: int = -1) -> Prior:
        return Prior(self.T[index], None, None, self.matching[index], self.source)  # type: ignore[arg-type]

    def add_map_fix(self, fix: MapFix) -> None:
        return None


def read_mask(path: Path | None) -> np.ndarray | None:
    """The building mask of a mask file (None without one)."""
    if path is None or not Path(path).is_file():
        return None
    from fusionloc.matching.masks import read_building_mask

    return read_building_mask(path)


def read_sky(path: Path | None) -> np.ndarray | None:
    """The sky of a Cityscapes-palette mask file (None for binary masks or none)."""
    if path is None or not Path(path).is_file():
        return None
    from fusionloc.matching.masks import read_sky_mask

    return read_sky_mask(path)


def frame_inputs(frame: Frame, camera: CameraModel) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """(image (H,W,3) uint8 RGB, building mask, sky mask) of a frame at the camera's size: shrunk by area
    averaging, enlarged bilinearly, masks by nearest neighbour.  Unreadable files raise InputError."""
    import cv2

    from fusionloc.datasets.drive import read_image

    img = read_image(frame.image)
    mask, sky = read_mask(frame.mask), read_sky(frame.mask)
    size = (camera.width, camera.height)
    if (img.shape[1], img.shape[0]) != size:
        interp = cv2.INTER_AREA if img.shape[1] > camera.width else cv2.INTER_LINEAR
        img = cv2.resize(img, size, interpolation=interp)
        mask, sky = (None if m is None else cv2.resize(m.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0
                     for m in (mask, sky))
    return img, mask, sky


class FramePrefetch:
    """Reads the next frame, runs the shipped segmentation on it and makes what the matcher takes from the
    image alone (``frontend.prepare_frame``), in a thread while the frontend works on this one: none of it
    depends on the prior, and the frontend leaves one of two cores idle for much of a frame.  ``take(frame)``
    gives (image, building mask, sky mask, segment, prepared) for ``frame_masks`` and ``localize_frame``:
    computed ahead where ``ahead(frame)`` was called for it, else now; the same values either way."""

    def __init__(self, camera: CameraModel, matching: MatchingConfig, enabled: bool, method: str = "model_edges"):
        self.camera, self.matching, self.method = camera, matching, method
        self._pool = None
        if enabled:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="fusionloc-prefetch")
        self._pending: tuple[Frame, object] | None = None

    def _load(self, frame: Frame, segment_ahead: bool = True):
        from fusionloc.frontend import prepare_frame
        from fusionloc.segmentation.frames import shipped_segmentation

        image, mask, sky = frame_inputs(frame, self.camera)
        # the run's settings: what the image alone gives does not depend on the per-frame choices (the matcher
        # takes it only where the settings it was made with match)
        prepared = prepare_frame(image, self.camera, self.method, self.matching)
        segment = functools.partial(shipped_segmentation, network=self.matching.shipped_network)
        if segment_ahead and mask is None and self.matching.shipped_segmentation and \
                not self.matching.segmentation_model:
            seg = shipped_segmentation(image, self.matching.shipped_network)
            segment = (lambda img: seg)  # noqa: E731
        return image, mask, sky, segment, prepared

    def ahead(self, frame: Frame) -> None:
        if self._pool is not None:
            self._pending = (frame, self._pool.submit(self._load, frame))

    def take(self, frame: Frame):
        """(image, mask, sky, segment(image) -> Segmentation or None, prepared); an unreadable frame raises
        here."""
        pending, self._pending = self._pending, None
        if pending is not None and pending[0] is frame:
            return pending[1].result()  # type: ignore[attr-defined]
        return self._load(frame, segment_ahead=False)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


def prefetch_enabled(cfg: FusionlocConfig) -> bool:
    """A prefetch thread where a spare core is there to run it (not in a one-thread Dask worker)."""
    import os

    from fusionloc.render.camera import ray_threads

    return bool(cfg.run.prefetch_frames) and ray_threads() != 1 and (os.cpu_count() or 1) > 1


def heading_starts(T_world_cam: np.ndarray, n: int, within_deg: float = 180.0) -> list[np.ndarray]:
    """The camera turned about the world vertical through its centre to ``n`` evenly spaced headings, the first
    its own; only those within ``within_deg`` of it and half a spacing (their search basins cover that much)."""
    from scipy.spatial.transform import Rotation

    out = []
    for k in range(n):
        turn = (360.0 * k / n + 180.0) % 360.0 - 180.0
        if abs(turn) > within_deg + 180.0 / n + 1e-9:
            continue
        T = np.array(T_world_cam, float, copy=True)
        T[:3, :3] = Rotation.from_euler("z", np.radians(turn)).as_matrix() @ T[:3, :3]
        out.append(T)
    return out


def wide_heading_search(matching: MatchingConfig, n: int) -> MatchingConfig:
    """model_edges' region search spread to half the spacing of ``n`` heading starts, its rotation gate to
    the whole spacing."""
    me = matching.model_edges
    spread = max(me.region_sigma_deg, 180.0 / n)
    update = {"region_search": True, "region_sigma_deg": spread, "max_jump_deg": max(me.max_jump_deg, 2 * spread)}
    return matching.model_copy(update={"model_edges": me.model_copy(update=update)})


def without_given_masks(matching: MatchingConfig) -> MatchingConfig:
    """The settings for a frame whose masks the segmentation computed: 'given_masks' choices off."""
    me = matching.model_edges
    computed = me.for_computed_masks()
    return matching if computed is me else matching.model_copy(update={"model_edges": computed})


def _count_heading_search(prior: Prior, n_starts: int, n_all: int) -> None:
    from fusionloc.counted import count

    if prior.source.endswith(NO_HEADING_YET):
        count("heading not known yet: searched",
              f"{n_starts} of {n_all} headings tried on the drive's first frames, before the GNSS track or a map "
              "fix gives the heading")
    elif n_starts >= n_all:  # the image alone checks the heading found: a run that can should give it
        count("heading unknown: searched in every frame",
              f"{n_all} headings tried, a fix kept only from the one the masks fit best; --prior-heading gives "
              "the heading where it is known")
    else:
        count("heading from the photo's compass: searched around it",
              f"{n_starts} of {n_all} headings tried, within twice fusion.compass.sigma_deg "
              f"({prior.heading_sigma_deg:g} deg) of each photo's GPSImgDirection")


HEADING_NOT_BEST = "the best-fitting heading gave no fix"


def best_of(records: list[FrameRecord], spacing_deg: float | None = None,
            region_sigma_m: float | None = None) -> FrameRecord:
    """Of the records from several heading starts, the fix with the most inliers (then the smallest residual)
    among those whose region search ended in the heading that fits the masks best; a failure names how many
    starts were tried.

    The best-fitting heading is the region pose of lowest region cost over all starts, and a start ended
    there when its region heading lies within half the start spacing of it (and, with ``region_sigma_m``, the
    region search's own position error, its region position within what two such errors explain).  A fix from
    any other heading is refused: where the best-fitting heading's own matching failed, the fix another start
    found sees the street from a heading the silhouette fits worse, and such fixes confirm each other across
    frames.  spacing_deg: the starts' spacing where they do not go all round (a compass's window), else 360 over
    their number."""
    ok = [r for r in records if r.ok]
    spacing = 360.0 / max(len(records), 1) if spacing_deg is None else spacing_deg
    if len(records) > 1 and ok:
        ok = in_best_heading(records, spacing, region_sigma_m)
        if not ok:  # the best-fitting start failed: its record, with why
            r = min(records, key=_region_cost)
            return replace(r, reason=f"{HEADING_NOT_BEST} ({r.reason}; of {len(records)} headings)",
                           match_info=dict(r.match_info, heading_starts=len(records), heading_fixes=0,
                                           heading_cost_ratio=heading_cost_ratio(records, spacing),
                                           headings_tried=[start_summary(x) for x in records]))
    if not ok:
        r = records[0]
        return r if len(records) == 1 else replace(r, reason=f"{r.reason} (none of {len(records)} headings)")
    best = max(ok, key=lambda r: (r.n_inliers, -(r.residual_rms_px or 0.0)))
    if len(records) > 1:
        best = replace(best, match_info=dict(best.match_info, heading_starts=len(records), heading_fixes=len(ok),
                                             heading_cost_ratio=heading_cost_ratio(records, spacing),
                                             headings_tried=[start_summary(r) for r in records]))
    return best


def _region_cost(r: FrameRecord) -> float:
    c = (r.match_info or {}).get("region_cost")
    return float(c) if c is not None and np.isfinite(c) else np.inf


def _region_heading(r: FrameRecord) -> float | None:
    return camera_heading_deg((r.match_info or {}).get("T_region"))


#: two region poses are one when their horizontal distance is within this many sigmas of its spread (the
#: chi-square 99 % quantile of 2 degrees of freedom), each pose off by the region search's own position error
SAME_REGION_POSE_SIGMAS = float(np.sqrt(9.21))


def _region_xy(r: FrameRecord) -> np.ndarray:
    return np.asarray(r.match_info["T_region"], float)[:2, 3]


def _best_region(records: list[FrameRecord], spacing_deg: float, region_sigma_m: float | None = None
                 ) -> tuple[FrameRecord, list[FrameRecord]] | None:
    """The start whose region search ended at the lowest cost, and the starts that ended elsewhere: in another
    heading (beyond half the start spacing of it) or, with ``region_sigma_m``, at a position farther from it
    than two region poses each that far off explain; None where no start has a region pose."""
    scored = [r for r in records if np.isfinite(_region_cost(r)) and _region_heading(r) is not None]
    if not scored:
        return None
    best = min(scored, key=_region_cost)
    h0, half_spacing = _region_heading(best), spacing_deg / 2.0
    reach = np.inf if region_sigma_m is None else SAME_REGION_POSE_SIGMAS * np.sqrt(2.0) * region_sigma_m
    elsewhere = [r for r in scored if abs((_region_heading(r) - h0 + 180.0) % 360.0 - 180.0) > half_spacing
                 or np.linalg.norm(_region_xy(r) - _region_xy(best)) > reach]
    return best, elsewhere


def in_best_heading(records: list[FrameRecord], spacing_deg: float, region_sigma_m: float | None = None
                    ) -> list[FrameRecord]:
    """The fixes among ``records`` (one per heading start, ``spacing_deg`` apart) whose region search ended in
    the best-fitting heading (``_best_region``); all fixes where no start has a region pose."""
    ok = [r for r in records if r.ok]
    found = _best_region(records, spacing_deg, region_sigma_m)
    if found is None:
        return ok
    elsewhere = {id(r) for r in found[1]}
    return [r for r in ok if _region_heading(r) is not None and id(r) not in elsewhere]


def heading_cost_ratio(records: list[FrameRecord], spacing_deg: float) -> float | None:
    """The lowest region cost of the starts that ended in another heading over the best start's: near 1, the
    masks do not tell the headings apart."""
    found = _best_region(records, spacing_deg)
    if found is None or not found[1] or _region_cost(found[0]) <= 0:
        return None
    return float(min(map(_region_cost, found[1])) / _region_cost(found[0]))


def camera_heading_deg(T_world_cam) -> float | None:
    """Heading of the optical axis in the world's xy plane, degrees counter-clockwise from +x (None without a
    pose)."""
    if T_world_cam is None:
        return None
    z = np.asarray(T_world_cam, float)[:3, 2]
    return float(np.degrees(np.arctan2(z[1], z[0])))


def start_summary(r: FrameRecord) -> dict:
    """One heading start's outcome: where its region search ended, at what cost, and the frontend's verdict."""
    mi = r.match_info or {}
    return {"heading_deg": camera_heading_deg(mi.get("T_region")), "region_cost": mi.get("region_cost"),
            "ok": r.ok, "reason_code": r.reason_code.value, "n_inliers": r.n_inliers,
            "fix_heading_deg": camera_heading_deg(r.T_world_cam)}


def prior_view(vc, camera: CameraModel, prior: Prior, cfg: FusionlocConfig):
    """The city model seen from the frame's prior, for the segmentation to be refined by (its band as wide as
    the prior's sigma: the predictor's covariance, or the configured offsets of a perturbed reference)."""
    from fusionloc.segmentation.frames import PriorView, sigmas_from_cov

    cov_rot_world = None
    if prior.cov is not None and np.all(np.isfinite(prior.cov)):
        sigma_pos, sigma_rot = sigmas_from_cov(prior.cov)
        if prior.T_world_body is not None and prior.matching.refine_band == "per_axis":
            # the body's rotation covariance turned into world axes
            R = np.asarray(prior.T_world_body, float)[:3, :3]
            cov_rot_world = R @ np.asarray(prior.cov, float)[:3, :3] @ R.T
    else:
        sigma_pos, sigma_rot = cfg.run.prior_offset_m, float(np.deg2rad(cfg.run.prior_offset_deg))
    return PriorView(vc, camera, prior.T_world_cam, sigma_pos, sigma_rot, cov_rot_world)


def localize_frames(frames: Sequence[Frame], priors: PriorSource, vc, camera: CameraModel, cfg: FusionlocConfig,
                    *, lod: int, methods: Sequence[str] | None = None,
                    T_true_cam: Sequence[np.ndarray] | None = None,
                    cached: Callable[[Frame, Prior], FrameRecord | None] | None = None,
                    store: Callable[[Frame, Prior, FrameRecord], FrameRecord] | None = None,
                    on_frame: Callable[[Frame, FrameRecord, Prior, np.ndarray | None], None] | None = None,
                    progress: bool = False, desc: str = "") -> dict[str, list[FrameRecord]]:
    """Every frame through the frontend with every method, in time order; method -> records.

    vc: a VirtualCamera, or a function that makes one (called once, only when a frame is not cached);
    T_true_cam: (N,4,4) reference camera poses for the records' errors; cached(frame, prior): a stored record
    of the first method made from this prior (then the frame is not computed); store(frame, prior, record):
    keeps it and returns what a later ``cached`` gives; on_frame(frame, record, prior, image or None): after
    each frame (the first method's record).  The first method's fixes go to the prior source (a causal prior
    learns from them)."""
    from tqdm import tqdm

    from fusionloc.counted import STDERR
    from fusionloc.frontend import localize_frame
    from fusionloc.segmentation.frames import frame_masks, frame_masks_refined_later, warn_unsegmented

    mask_counts: Counter = Counter()
    methods = list(methods or [cfg.run.method])
    out: dict[str, list[FrameRecord]] = {m: [] for m in methods}
    make_vc = vc if callable(vc) and not hasattr(vc, "render") else None
    bar = tqdm(frames, desc=desc or f"LoD{lod} frames", unit="frame", disable=not progress, leave=False,
               file=STDERR)
    n_ok = 0
    prefetch = FramePrefetch(camera, cfg.matching, prefetch_enabled(cfg), methods[0])
    try:
        for k, frame in enumerate(bar):
            T_true = None if T_true_cam is None else np.asarray(T_true_cam[k], float)
            prior = priors.at(frame.t, T_true, index=k)
            image = None
            recs: dict[str, FrameRecord] = {}
            first = cached(frame, prior) if cached is not None else None
            if first is not None:
                recs[methods[0]] = first
            else:
                if make_vc is not None:
                    vc, make_vc = make_vc(), None
                if hasattr(type(vc), "follow"):  # a tiled model's window moves with the drive
                    vc.follow(prior.T_world_cam[:3, 3])
                try:
                    image, mask, sky, segment, prepared = prefetch.take(frame)
                    if k + 1 < len(frames):
                        prefetch.ahead(frames[k + 1])
                    masks_given = mask is not None
                    me = prior.matching.model_edges
                    refine = None
                    if me.computed_masks_refined_at != "prior" and me.region_search:
                        mask, sky, refine = frame_masks_refined_later(
                            image, mask, sky, prior.matching, mask_counts, prior_view(vc, camera, prior, cfg),
                            me.region_pose_sigma_m, float(np.deg2rad(me.region_pose_sigma_deg)), segment=segment)
                    else:
                        mask, sky = frame_masks(image, mask, sky, prior.matching, mask_counts,
                                                prior_view=prior_view(vc, camera, prior, cfg), segment=segment)
                except FusionlocError as e:  # an unreadable frame is skipped with its reason
                    for m in methods:
                        recs[m] = FrameRecord(t=frame.t, lod=lod, method=m, reason=str(e), reason_code=Reason.BAD_IMAGE)
                else:
                    for m in methods:
                        matching = prior.matching if m == cfg.run.method else cfg.matching
                        if not masks_given:
                            matching = without_given_masks(matching)
                        starts = [prior.T_world_cam]
                        if not prior.heading_known:
                            starts = heading_starts(prior.T_world_cam, cfg.run.heading_starts,
                                                    2.0 * float(prior.heading_sigma_deg or 180.0))
                            matching = wide_heading_search(matching, cfg.run.heading_starts)
                            _count_heading_search(prior, len(starts), cfg.run.heading_starts)
                        tried = [localize_frame(image, mask, vc, camera, T, t=frame.t, lod=lod, method=m,
                                                matching_cfg=matching, resection_cfg=cfg.resection,
                                                T_world_cam_true=T_true, sky=sky,
                                                refine_masks=refine if m == "model_edges" else None,
                                                prepared=prepared if m == methods[0] else None)[1]
                                 for T in starts]
                        recs[m] = best_of(tried, 360.0 / cfg.run.heading_starts,
                                          matching.model_edges.region_pose_sigma_m)
                for m in methods:
                    recs[m] = replace(recs[m], frame=frame.index, t=frame.t, lod=lod, T_prior_cam=prior.T_world_cam)
                if store is not None:
                    recs[methods[0]] = store(frame, prior, recs[methods[0]])
            fix = recs[methods[0]].fix()
            if not fix.ok:
                log.debug("frame %d (LoD%d): no map fix: %s", frame.index, lod, fix.reason)
            priors.add_map_fix(fix)
            for m in methods:
                out[m].append(recs[m])
            if on_frame is not None:
                on_frame(frame, recs[methods[0]], prior, image)
            n_ok += fix.ok
            bar.set_postfix(ok=n_ok)
    finally:
        prefetch.close()
    bar.close()
    warn_unsegmented(mask_counts, f"LoD{lod}")
    return out
