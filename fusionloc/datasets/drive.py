"""The drive folder: the one format that the simulator writes and real-data adapters produce.

    DRIVE/
      manifest.json     {"format": "fusionloc-drive", "version": 1, "name", "crs", "origin": [x, y, z],
                         "camera": "camera.json", "frames": "frames.csv", "gnss": "gnss.csv",
                         "reference": "reference.tum" | null,
                         "models": {"2": "models/lod2.gml", "3": "models/lod3.gml"}, "seed": int | null,
                         "meta": {...}}
      camera.json       {"width", "height", "fx", "fy", "cx", "cy", "dist": [k1, k2, p1, p2, k3],
                         "T_body_cam": 4x4 nested list, "lever_arm": [x, y, z] (GNSS antenna in the body frame)}
      frames.csv        t,image,mask          (paths relative to DRIVE; mask may be empty)
      gnss.csv          t,x,y,z,sigma_x,sigma_y,sigma_z   (antenna, local frame, reported 1-sigma)
      reference.tum     T_world_body of the reference trajectory (local frame), TUM format
      images/, masks/   frames (PNG or JPEG); masks in the Cityscapes palette or binary 0/255
      models/           city models (any format the readers take)

Every position in the folder is in the local frame: project CRS coordinates minus ``origin``.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fusionloc.errors import InputError
from fusionloc.types import CameraModel, GnssFix, Trajectory

FORMAT_NAME = "fusionloc-drive"
FORMAT_VERSION = 1


@dataclass(frozen=True)
class Frame:
    index: int
    t: float
    image: Path
    mask: Path | None


@dataclass(frozen=True)
class Drive:
    root: Path
    name: str
    crs: str | None
    origin: np.ndarray
    camera: CameraModel
    T_body_cam: np.ndarray
    lever_arm: np.ndarray
    frames: list[Frame]
    gnss: list[GnssFix]
    reference: Trajectory | None
    models: dict[int, Path]
    seed: int | None = None
    meta: dict = field(default_factory=dict)

    def model_path(self, lod: int) -> Path:
        if lod in self.models:
            return self.models[lod]
        lower = [k for k in self.models if k <= lod]
        if not lower:
            raise InputError(self.root / "manifest.json", f"no city model for LoD {lod} (have {sorted(self.models)})")
        return self.models[max(lower)]


def camera_to_json(camera: CameraModel, T_body_cam: np.ndarray, lever_arm: np.ndarray) -> dict:
    return {"width": camera.width, "height": camera.height, "fx": camera.fx, "fy": camera.fy,
            "cx": camera.cx, "cy": camera.cy, "dist": list(map(float, camera.dist)),
            "T_body_cam": np.asarray(T_body_cam, float).tolist(), "lever_arm": list(map(float, lever_arm))}


def reference_path(root: Path, man: dict) -> Path | None:
    """The reference a manifest names; like the other tables, at its default name where the manifest does not
    name it; null: none."""
    name = man.get("reference", "reference.tum" if (root / "reference.tum").is_file() else None)
    return root / name if name else None


def has_reference(root: str | Path) -> bool:
    """Whether the drive folder at ``root`` has a reference (True where its manifest cannot be read: loading the
    drive says what is wrong with it)."""
    root = Path(root)
    try:
        man = json.loads((root / "manifest.json").read_text())
    except (OSError, json.JSONDecodeError):
        return True
    return not isinstance(man, dict) or reference_path(root, man) is not None


def camera_from_json(d: dict, path: Path) -> tuple[CameraModel, np.ndarray, np.ndarray]:
    missing = [k for k in ("width", "height", "fx", "fy", "cx", "cy") if k not in d]
    if missing:
        raise InputError(path, f"a camera needs width, height, fx, fy, cx, cy; missing: {', '.join(missing)}")
    try:
        dist = tuple(float(x) for x in d.get("dist", [0, 0, 0, 0, 0]))
        dist = (dist + (0.0,) * 5)[:5]
        cam = CameraModel(int(d["width"]), int(d["height"]), float(d["fx"]), float(d["fy"]),
                          float(d["cx"]), float(d["cy"]), dist)
        T = np.asarray(d.get("T_body_cam", np.eye(4).tolist()), float)
        lever = np.asarray(d.get("lever_arm", [0, 0, 0]), float)
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(path, f"bad camera description ({e!r}); needs width, height, fx, fy, cx, cy") from None
    if T.shape != (4, 4) or lever.shape != (3,):
        raise InputError(path, "T_body_cam must be 4x4 and lever_arm 3 numbers")
    from fusionloc.datasets.checks import check_camera

    check_camera(cam, T, lever, path)
    return cam, T, lever


def read_image(path: str | Path) -> np.ndarray:
    """A frame's image as (H,W,3) uint8 RGB; InputError naming the file when it cannot be read."""
    import cv2

    from fusionloc.counted import captured_stderr

    with captured_stderr(str(path)):  # libpng / OpenCV warnings become counted ones
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(path, "cannot read image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def load_drive(root: str | Path) -> Drive:
    root = Path(root)
    mpath = root / "manifest.json"
    if not mpath.is_file():
        raise InputError(root, "not a drive folder (no manifest.json)")
    try:
        man = json.loads(mpath.read_text())
    except json.JSONDecodeError as e:
        raise InputError(mpath, f"invalid JSON ({e})") from None
    if not isinstance(man, dict) or man.get("format") != FORMAT_NAME:
        raise InputError(mpath, f"'format' must be '{FORMAT_NAME}'")
    if man.get("version") != FORMAT_VERSION:
        raise InputError(mpath, f"'version' {man.get('version')!r} is not {FORMAT_VERSION}, the version this "
                                f"fusionloc reads")
    from fusionloc.datasets import checks

    origin = checks.check_origin(man.get("origin", [0, 0, 0]), mpath)
    checks.check_crs(man.get("crs"), mpath)
    cpath = root / man.get("camera", "camera.json")
    if not cpath.is_file():
        raise InputError(cpath, "file not found (the drive's camera: width, height, fx, fy, cx, cy, dist, T_body_cam)")
    try:
        cam_json = json.loads(cpath.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise InputError(cpath, f"cannot read camera ({e})") from None
    camera, T_body_cam, lever = camera_from_json(cam_json, cpath)

    frames = []
    fpath = root / man.get("frames", "frames.csv")
    if not fpath.is_file():
        raise InputError(fpath, "file not found (the drive's frame table: columns t,image,mask)")
    try:
        with open(fpath, newline="") as f:
            for i, row in enumerate(csv.DictReader(f)):
                mask = row.get("mask") or ""
                frames.append(Frame(i, float(row["t"]), root / row["image"], (root / mask) if mask else None))
                if not np.isfinite(frames[-1].t):
                    raise InputError(fpath, f"row {i + 2}: 't' = {row['t']} is not a finite number")
    except (OSError, KeyError, TypeError, ValueError) as e:
        raise InputError(fpath, f"bad frame table ({e!r}); columns t,image,mask") from None

    gnss = []
    gpath = root / man.get("gnss", "gnss.csv")
    if gpath.is_file():
        try:
            a = np.loadtxt(gpath, delimiter=",", skiprows=1, ndmin=2)
        except ValueError as e:
            raise InputError(gpath, f"bad GNSS table ({e}); columns t,x,y,z,sigma_x,sigma_y,sigma_z") from None
        if a.size and a.shape[1] != 7:
            raise InputError(gpath, "GNSS rows need 7 columns t,x,y,z,sigma_x,sigma_y,sigma_z")
        a = checks.check_gnss(a, gpath) if a.size else a
        gnss = [GnssFix(float(r[0]), r[1:4].copy(), r[4:7].copy()) for r in a]

    ref = None
    ref_path = reference_path(root, man)
    if ref_path is not None:
        from fusionloc.datasets.tum import read_tum

        ref = read_tum(ref_path, name="reference")
    try:
        models = {int(k): root / v for k, v in (man.get("models") or {}).items()}
    except (AttributeError, TypeError, ValueError):
        raise InputError(mpath, "'models' must map LoD numbers to paths, e.g. {\"2\": \"models/lod2.gml\"}") from None
    frames = checks.frames_within_span(frames, np.array([g.t for g in gnss]),
                                       None if ref is None else ref.t, fpath)
    checks.check_image_size(frames, camera, cpath)
    return Drive(root=root, name=man.get("name", root.name), crs=man.get("crs"),
                 origin=origin, camera=camera, T_body_cam=T_body_cam,
                 lever_arm=lever, frames=frames, gnss=gnss, reference=ref, models=models, seed=man.get("seed"),
                 meta=man.get("meta", {}))


def write_drive_tables(root: str | Path, *, name: str, crs: str | None, origin: np.ndarray, camera: CameraModel,
                       T_body_cam: np.ndarray, lever_arm: np.ndarray, frames: list[tuple[float, str, str]],
                       gnss: list[GnssFix], reference: Trajectory | None, models: dict[int, str],
                       seed: int | None = None, meta: dict | None = None) -> None:
    """Write manifest, camera, frame and GNSS tables and the reference (images and models are the caller's)."""
    from fusionloc.datasets.tum import write_tum

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    (root / "camera.json").write_text(json.dumps(camera_to_json(camera, T_body_cam, lever_arm), indent=2))
    with open(root / "frames.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t", "image", "mask"])
        for t, img, mask in frames:
            w.writerow([f"{t:.6f}", img, mask or ""])
    with open(root / "gnss.csv", "w") as f:
        f.write("t,x,y,z,sigma_x,sigma_y,sigma_z\n")
        for g in gnss:
            f.write(",".join(f"{v:.6f}" for v in [g.t, *g.position, *g.sigma]) + "\n")
    if reference is not None:
        write_tum(root / "reference.tum", reference)
    man = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "name": name, "crs": crs,
           "origin": list(map(float, origin)),
           "camera": "camera.json", "frames": "frames.csv", "gnss": "gnss.csv",
           "reference": "reference.tum" if reference is not None else None,
           "models": {str(k): v for k, v in models.items()}, "seed": seed, "meta": meta or {}}
    (root / "manifest.json").write_text(json.dumps(man, indent=2))
