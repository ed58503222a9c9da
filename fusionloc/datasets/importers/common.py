"""What both importers share: counted warnings, the model's CRS and ground, image scaling, the handheld mount."""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fusionloc.errors import InputError
from fusionloc.types import CameraModel

log = logging.getLogger("fusionloc.import")

# The frontend's pixel-based settings are tuned on the Route 3 camera (1232x1028); more pixels cost time
# in proportion and add no model detail an LoD2/LoD3 model can match.
DEFAULT_MAX_SIDE_PX = 1232

# The body of a photo or a bag without a mount: x along the optical axis, z up, so heading and pitch of the
# body are those of the view; the camera's z (forward) = body x, camera x (right) = -body y, camera y = -body z.
T_BODY_CAM_VIEW = np.array([[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0, 0, 0, 1.0]])


class WarningCounter:
    """Counted warnings: each logged once per kind up to ``show`` times, all counted for the summary."""

    def __init__(self, show: int = 5):
        self.counts: Counter[str] = Counter()
        self.show = show

    def warn(self, kind: str, message: str) -> None:
        self.counts[kind] += 1
        if self.counts[kind] <= self.show:
            log.warning("%s", message)
        elif self.counts[kind] == self.show + 1:
            log.warning("further '%s' warnings are only counted", kind)

    def summary(self) -> str:
        return ", ".join(f"{n} {k}" for k, n in sorted(self.counts.items())) or "none"

    @property
    def total(self) -> int:
        return int(sum(self.counts.values()))


@dataclass
class ModelContext:
    """The city model the drive is for: its project CRS, local origin, LoDs and ground heights."""

    path: Path
    crs: str
    origin: np.ndarray
    lods: list[int]
    ground_xy: np.ndarray   # (N,2) local frame: the lowest corner of each building (its ground)
    ground_z: np.ndarray    # (N,)
    bbox_min: np.ndarray    # (3,) local frame
    bbox_max: np.ndarray

    def ground_height(self, xy_local: np.ndarray, radius_m: float = 60.0) -> float | None:
        """Median ground height (local frame) of the buildings within ``radius_m`` of a point, None if none."""
        if len(self.ground_xy) == 0:
            return None
        d = np.hypot(*(self.ground_xy - np.asarray(xy_local)[:2]).T)
        near = d < radius_m
        if not near.any():
            return None
        return float(np.median(self.ground_z[near]))

    def drive_models(self) -> dict[int, str]:
        """The manifest's models entry: every LoD the file holds, by absolute path (the model stays put)."""
        return {lod: str(self.path.resolve()) for lod in self.lods}


def load_model_context(path: str | Path, source_crs: str | None = None) -> ModelContext:
    """The model's CRS, origin, LoDs, ground and extent; ``source_crs`` for a model that names no CRS."""
    from fusionloc.citymodel import load_city_model

    path = Path(path)
    mesh = load_city_model(path, source_crs=source_crs)
    if mesh.crs is None:
        raise InputError(path, "the city model names no CRS; GNSS positions cannot be placed in it")
    lods = sorted({int(x) for x in np.unique(mesh.tri_lod)} & {1, 2, 3, 4}) or [2]
    gxy, gz = [], []
    tri_b = mesh.tri_building
    if len(mesh.triangles) and (tri_b >= 0).any():
        order = np.argsort(tri_b, kind="stable")
        tb = tri_b[order]
        starts = np.flatnonzero(np.r_[True, tb[1:] != tb[:-1]])
        for s, e in zip(starts, np.r_[starts[1:], len(tb)]):
            if tb[s] < 0:
                continue
            v = mesh.vertices[mesh.triangles[order[s:e]].ravel()]
            low = v[np.argmin(v[:, 2])]
            gxy.append(low[:2])
            gz.append(low[2])
    return ModelContext(path=path, crs=mesh.crs, origin=np.asarray(mesh.origin, float), lods=lods,
                        ground_xy=np.asarray(gxy, float).reshape(-1, 2), ground_z=np.asarray(gz, float),
                        bbox_min=mesh.vertices.min(axis=0), bbox_max=mesh.vertices.max(axis=0))


def check_inside_model(ctx: ModelContext, xyz_local: np.ndarray, source: str, margin_m: float = 500.0) -> None:
    """Refuse positions far outside the model: the wrong model, or the wrong CRS."""
    xy = np.asarray(xyz_local, float)[:, :2]
    lo, hi = ctx.bbox_min[:2] - margin_m, ctx.bbox_max[:2] + margin_m
    inside = np.all((xy >= lo) & (xy <= hi), axis=1)
    if not inside.any():
        c = np.median(xy, axis=0)
        far = float(np.max(np.maximum(lo - c, c - hi)))
        raise InputError(source, f"the positions lie {far / 1000:.1f} km outside the city model {ctx.path.name} "
                                 f"(CRS {ctx.crs}): wrong model or area")


def scaled_size(width: int, height: int, max_side: int | None) -> float:
    """The factor that brings the longer side to ``max_side`` (never enlarging)."""
    if not max_side or max(width, height) <= max_side:
        return 1.0
    return max_side / max(width, height)


def resize_rgb(rgb: np.ndarray, camera: CameraModel, factor: float) -> tuple[np.ndarray, CameraModel]:
    """The image and its camera at ``factor`` times the resolution (area filter: no aliasing)."""
    import cv2

    if factor == 1.0:
        return rgb, camera
    cam = camera.scaled(factor)
    return cv2.resize(rgb, (cam.width, cam.height), interpolation=cv2.INTER_AREA), cam


def write_rgb(path: Path, rgb: np.ndarray, quality: int = 95) -> None:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    params = [cv2.IMWRITE_JPEG_QUALITY, quality] if path.suffix.lower() in (".jpg", ".jpeg") else []
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), params):
        raise InputError(path, "cannot write image")


def oriented_camera(camera: CameraModel, orientation: int) -> CameraModel:
    """The camera of the stored image after EXIF orientation ``orientation`` (1-8) has been applied.

    Orientation maps stored pixels (u, v) of a W x H image to displayed ones: 2 mirror, 3 rotate 180, 4 flip,
    5 transpose, 6 rotate 90 clockwise, 7 transverse, 8 rotate 90 counter-clockwise.  Radial terms do not change;
    the tangential ones follow the axes (a swap exchanges p1 and p2, a flipped axis negates the other's term).
    """
    W, H = camera.width, camera.height
    fx, fy, cx, cy = camera.fx, camera.fy, camera.cx, camera.cy
    k1, k2, p1, p2, k3 = camera.dist
    # (swap, flip_u, flip_v) of the displayed axes, for the normalised coordinates as for the pixels
    table = {1: (False, False, False), 2: (False, True, False), 3: (False, True, True), 4: (False, False, True),
             5: (True, False, False), 6: (True, True, False), 7: (True, True, True), 8: (True, False, True)}
    swap, flip_u, flip_v = table.get(orientation, table[1])
    if swap:
        W, H, fx, fy, cx, cy, p1, p2 = H, W, fy, fx, cy, cx, p2, p1
    if flip_u:
        cx, p2 = W - 1 - cx, -p2
    if flip_v:
        cy, p1 = H - 1 - cy, -p1
    return CameraModel(W, H, fx, fy, cx, cy, (k1, k2, p1, p2, k3))


def mark_intrinsics_source(drive_dir: str | Path, source: str) -> None:
    """Record in the drive's camera.json where its intrinsics come from ("exif", "calibration", "camera_info"):
    a run refines an EXIF focal length against the city model (fusionloc.focal) and leaves a calibration alone."""
    import json

    path = Path(drive_dir) / "camera.json"
    cam = json.loads(path.read_text())
    cam["intrinsics_source"] = source
    path.write_text(json.dumps(cam, indent=2))

