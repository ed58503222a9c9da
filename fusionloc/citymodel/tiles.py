"""Tiled city models: a folder of CityGML / CityJSON tiles (gzipped or not), its index, and corridor loading.

States publish LoD2 as tiles (1 km or 2 km squares, thousands of files for a city).  ``index_tiles`` reads each
tile once and writes ``tiles.json``: per tile its file, CRS, LoDs, building and polygon counts and its bounding
box in the index's common CRS.  ``load_model_near`` loads a single file whole, or from a folder / index only the
tiles whose bounding box comes within a corridor around the drive, merged into one mesh in the drive's frame.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from fusionloc.errors import InputError
from fusionloc.types import SemanticMesh

log = logging.getLogger(__name__)

INDEX_NAME = "tiles.json"
INDEX_FORMAT = "fusionloc-tile-index"
INDEX_VERSION = 1
_TILE_SUFFIXES = (".gml", ".xml", ".citygml", ".json", ".jsonl")


def is_tiled(path) -> bool:
    """True for a folder of tiles or a tile index file."""
    p = Path(path)
    return p.is_dir() or (p.is_file() and p.name.endswith(".json") and _is_index(p))


def _is_index(p: Path) -> bool:
    try:
        with open(p, "rb") as f:
            head = f.read(200)
    except OSError:
        return False
    return INDEX_FORMAT.encode() in head


def tile_files(folder: Path) -> list[Path]:
    """The city-model files below ``folder`` (recursively, sorted), the index itself excluded."""
    from fusionloc.citymodel._io import base_name

    out = []
    for p in sorted(folder.rglob("*")):
        if p.is_file() and p.name != INDEX_NAME and base_name(p).endswith(_TILE_SUFFIXES):
            out.append(p)
    return out


def _tile_entry(path: Path, folder: Path, crs, source_crs) -> tuple[dict, str]:
    """One tile's index entry, with its bbox in ``crs`` (None: the tile's own CRS, returned as the 2nd value)."""
    from fusionloc.citymodel import model_stats

    mesh, s = model_stats(path, source_crs=source_crs, project_crs=crs)
    entry = {"file": path.relative_to(folder).as_posix(), "crs": s.crs, "lods": s.lods_available,
             "buildings": s.buildings, "triangles": s.triangles, "bbox": s.bbox, "warnings": s.warnings}
    return entry, mesh.crs


def index_tiles(folder, *, crs: str | None = None, source_crs: str | None = None, out=None,
                progress: bool = False) -> dict:
    """Index the tiles of ``folder`` and write the index (default ``folder/tiles.json``); returns it.

    crs: the index's common CRS (default: the first tile's, or its UTM zone when that is geographic).
    source_crs: the CRS of tiles that name none.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(folder, "not a folder of tiles")
    files = tile_files(folder)
    if not files:
        raise InputError(folder, f"no city-model tiles ({', '.join(_TILE_SUFFIXES)}, optionally .gz) in the folder")
    from tqdm import tqdm

    tiles, empty = [], []
    for p in tqdm(files, desc="index tiles", unit="tile", disable=not progress, leave=False):
        try:
            entry, tile_crs = _tile_entry(p, folder, crs, source_crs)
        except InputError as e:
            if "has no surfaces" not in str(e):
                raise
            empty.append(p.relative_to(folder).as_posix())  # a tile without buildings: nothing to load
            continue
        if crs is None:
            crs = tile_crs
        tiles.append(entry)
    if empty:
        log.warning("%s: %d tiles without building surfaces left out of the index", folder, len(empty))
    index = {"format": INDEX_FORMAT, "version": INDEX_VERSION, "crs": crs, "tiles": tiles,
             "buildings": sum(t["buildings"] for t in tiles), "without_buildings": empty}
    out = Path(out) if out is not None else folder / INDEX_NAME
    out.write_text(json.dumps(index))
    return index


def read_index(path) -> tuple[dict, Path]:
    """The tile index at ``path`` (an index file, or a folder holding one) and the folder its files are in."""
    p = Path(path)
    ipath = p / INDEX_NAME if p.is_dir() else p
    if not ipath.is_file():
        raise InputError(p, f"a tile folder needs its index: run `fusionloc model index {p}` once")
    try:
        index = json.loads(ipath.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise InputError(ipath, f"cannot read the tile index ({e})") from None
    if not isinstance(index, dict) or index.get("format") != INDEX_FORMAT:
        raise InputError(ipath, f"'format' must be '{INDEX_FORMAT}'")
    if index.get("version") != INDEX_VERSION:
        raise InputError(ipath, f"tile index version {index.get('version')!r} is not {INDEX_VERSION}; "
                                f"rebuild it with `fusionloc model index`")
    for k, t in enumerate(index.get("tiles") or []):
        bb = np.asarray(t.get("bbox"), float) if isinstance(t, dict) else None
        if bb is None or bb.shape != (2, 3) or not np.all(np.isfinite(bb)) or not isinstance(t.get("file"), str):
            raise InputError(ipath, f"tile {k} needs 'file' and a finite 'bbox' [[x, y, z], [x, y, z]]")
    return index, ipath.parent


def _densify(xy: np.ndarray, step: float) -> np.ndarray:
    if len(xy) < 2:
        return xy
    out = [xy[:1]]
    for a, b in zip(xy[:-1], xy[1:]):
        n = int(np.ceil(np.linalg.norm(b - a) / step))
        if n > 1:
            out.append(a + (b - a) * (np.arange(1, n + 1)[:, None] / n))
        else:
            out.append(b[None])
    return np.concatenate(out)


def tiles_near(index: dict, track_xy: np.ndarray, radius_m: float) -> list[dict]:
    """The tiles whose horizontal bbox comes within ``radius_m`` of the track (x/y in the index's CRS)."""
    tiles = index.get("tiles") or []
    if not tiles or len(track_xy) == 0:
        return []
    pts = _densify(np.asarray(track_xy, float)[:, :2], max(radius_m / 2.0, 1.0))
    lo = np.array([t["bbox"][0][:2] for t in tiles], float)
    hi = np.array([t["bbox"][1][:2] for t in tiles], float)
    keep = np.zeros(len(tiles), bool)
    for start in range(0, len(pts), 4096):  # bounded memory: tiles x a block of track points
        p = pts[start:start + 4096]
        gap = np.maximum(np.maximum(lo[:, None] - p[None], p[None] - hi[:, None]), 0.0)
        keep |= (np.hypot(gap[..., 0], gap[..., 1]) <= radius_m).any(axis=1)
    return [t for t, k in zip(tiles, keep) if k]


def load_tiles_near(path, track_local: np.ndarray, radius_m: float, *, lod: int | None, project_crs,
                    origin: np.ndarray, source_crs: str | None = None,
                    generalize_to_lod2: bool = False) -> tuple[SemanticMesh, list[str]]:
    """The tiles of a folder / index within ``radius_m`` of the track, as one mesh in the drive's frame.

    track_local: (N,2|3) track in the drive's local frame (project_crs minus origin).  Returns the mesh and the
    files loaded.
    """
    from fusionloc import geo
    from fusionloc.citymodel import load_city_model

    index, folder = read_index(path)
    project_crs = project_crs or index.get("crs")
    origin = np.asarray(origin, float).reshape(3)
    track = np.asarray(track_local, float)[:, :2] + origin[:2]
    if index.get("crs") and project_crs and geo.crs_name(geo.parse_srs(index["crs"])) != \
            geo.crs_name(geo.parse_srs(project_crs)):
        xyz = np.column_stack([track, np.zeros(len(track))])
        track = geo.transform_points(xyz, geo.parse_srs(project_crs), geo.parse_srs(index["crs"]), path)[:, :2]
    chosen = tiles_near(index, track, radius_m)
    if not chosen:
        raise InputError(path, f"no tile of the index lies within {radius_m:g} m of the drive (is the drive in "
                               f"the index's CRS {index.get('crs')}?)")
    meshes, files = [], []
    for t in chosen:
        f = folder / t["file"]
        try:
            m = load_city_model(f, lod=lod, generalize_to_lod2=generalize_to_lod2, source_crs=source_crs,
                                project_crs=project_crs, origin=origin)
        except InputError as e:
            if "has no surfaces at LoD" in str(e):  # a tile without the LoD asked for adds nothing
                continue
            raise
        meshes.append(m)
        files.append(str(f))
    log.info("%s: %d of %d tiles within %g m of the drive", path, len(files), len(index["tiles"]), radius_m)
    mesh = SemanticMesh.concatenate(meshes)
    return mesh, files


def load_model_near(path, track_local: np.ndarray, radius_m: float, *, lod: int | None, project_crs, origin,
                    source_crs=None, generalize_to_lod2: bool = False) -> SemanticMesh:
    """A run's city model: one file loaded whole, or a tile folder / index loaded along the track only."""
    from fusionloc.citymodel import load_city_model

    if is_tiled(path):
        if len(track_local) == 0:
            raise InputError(path, "a tiled model needs a track (GNSS or reference) to choose its tiles")
        return load_tiles_near(path, track_local, radius_m, lod=lod, project_crs=project_crs, origin=origin,
                               source_crs=source_crs, generalize_to_lod2=generalize_to_lod2)[0]
    return load_city_model(path, lod=lod, generalize_to_lod2=generalize_to_lod2, source_crs=source_crs,
                           project_crs=project_crs, origin=origin)
