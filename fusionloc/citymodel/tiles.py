"""Tiled city models: a folder of CityGML / CityJSON tiles (gzipped or not), its index, and corridor loading.

States publish LoD2 as tiles (1 km or 2 km squares, thousands of files for a city).  ``index_tiles`` reads each
tile once and writes ``tiles.json``: per tile its file, CRS, LoDs, building and polygon counts and its bounding
box in the index's common CRS.  ``load_model_near`` loads a single file whole, or from a folder / index only the
tiles whose bounding box comes within a corridor around the drive, merged into one mesh in the drive's frame.
"""

from __future__ import annotations

import json
import logging
import os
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


def _raw_extent(raw, source_crs, crs) -> tuple[list, str]:
    """The bbox of a tile's raw polygons in ``crs`` (None: the tile's own CRS, or its UTM zone), and that CRS."""
    from fusionloc import geo

    groups: dict = {}
    for p in raw.polygons:
        groups.setdefault(p.srs or raw.default_srs or source_crs, []).append(p.rings[0])
    for c in raw.chunks:
        groups.setdefault(c.srs or raw.default_srs or source_crs, []).append(c.vertices)
    if None in groups:
        raise InputError(raw.path, "the tile names no CRS (srsName / referenceSystem); give --source-crs")
    dst = None if crs is None else geo.parse_srs(crs, raw.path)
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for srs, rings in groups.items():
        src = geo.parse_srs(srs, raw.path)
        v = np.concatenate(rings)
        if raw.axis_order_of_crs and geo.lat_first(src) and np.all(np.abs(v[:, 0]) <= 90.0):
            v = v[:, [1, 0, 2]]
        if dst is None:
            dst = geo.default_project_crs(src, v)
        v = geo.transform_points(v, src, dst, raw.path)
        lo, hi = np.minimum(lo, v.min(axis=0)), np.maximum(hi, v.max(axis=0))
    return [lo.tolist(), hi.tolist()], geo.crs_name(dst)


def _tile_entry(path: Path, folder: Path, crs, source_crs) -> tuple[dict, str]:
    """One tile's index entry from its polygons (no triangulation), bbox in ``crs`` (None: the tile's own)."""
    from fusionloc.citymodel import read_raw

    raw = read_raw(path)
    if not raw.polygons and not raw.chunks:
        raise InputError(path, "the city model has no surfaces")
    bbox, tile_crs = _raw_extent(raw, source_crs, crs)
    entry = {"file": path.relative_to(folder).as_posix(), "crs": tile_crs, "format": raw.fmt,
             "lods": sorted({p.lod for p in raw.polygons} | {c.lod for c in raw.chunks}),
             "buildings": len({p.building for p in raw.polygons}), "polygons": len(raw.polygons),
             "bbox": bbox, "warnings": dict(raw.warnings)}
    return entry, tile_crs


def _buildings_near(raw, track_project: np.ndarray, project_crs, source_crs, radius_m: float) -> None:
    """Drop (in place) the polygons of buildings whose bbox lies entirely beyond ``radius_m`` of the track:
    the cull after loading would remove every triangle of them, so they are not triangulated at all."""
    from scipy.spatial import cKDTree

    from fusionloc import geo

    if not raw.polygons or len(track_project) == 0:
        return
    dst = geo.parse_srs(project_crs, raw.path)
    nb = len(raw.building_ids)
    lo, hi = np.full((nb, 2), np.inf), np.full((nb, 2), -np.inf)
    for p in raw.polygons:
        r = p.rings[0]
        lo[p.building] = np.minimum(lo[p.building], r[:, :2].min(axis=0))
        hi[p.building] = np.maximum(hi[p.building], r[:, :2].max(axis=0))
    srs = {p.srs or raw.default_srs or source_crs for p in raw.polygons}
    if len(srs) != 1 or None in srs:
        return  # mixed or missing CRS: leave it to build_mesh, which reports them
    src = geo.parse_srs(srs.pop(), raw.path)
    if geo.is_geographic(src):
        return
    xyz = np.column_stack([track_project[:, :2], np.zeros(len(track_project))])
    track = geo.transform_points(xyz, dst, src, raw.path)[:, :2]
    tree = cKDTree(_densify(track, max(radius_m / 4.0, 1.0)))
    have = np.all(np.isfinite(lo), axis=1)
    centre, half = (lo + hi) / 2, np.hypot(*((hi - lo) / 2).T)
    near = np.zeros(nb, bool)
    if have.any():
        d, _ = tree.query(centre[have])
        near[have] = d <= radius_m + half[have] + radius_m / 4.0  # the densified track's spacing as slack
    raw.polygons = [p for p in raw.polygons if near[p.building]]


def index_tiles(folder, *, crs: str | None = None, source_crs: str | None = None, out=None,
                progress: bool = False) -> dict:
    """Index the tiles of ``folder`` and write the index (default ``folder/tiles.json``); returns it.

    crs: the index's common CRS (default: the first tile's, or its UTM zone when that is geographic).
    source_crs: the CRS of tiles that name none.
    """
    from fusionloc.citymodel import check_given_crs

    check_given_crs(source_crs, crs)  # the index's bboxes are searched within a radius in metres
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
    out = Path(out) if out is not None else folder / INDEX_NAME
    if out.parent.resolve() != folder.resolve():  # an index beside a read-only folder: its files relative to it
        for t in tiles:
            t["file"] = Path(os.path.relpath((folder / t["file"]).resolve(), out.parent.resolve())).as_posix()
    index = {"format": INDEX_FORMAT, "version": INDEX_VERSION, "crs": crs, "tiles": tiles,
             "buildings": sum(t["buildings"] for t in tiles), "without_buildings": empty}
    try:
        out.write_text(json.dumps(index))
    except OSError as e:
        raise InputError(out, f"cannot write the tile index ({e.strerror}); give --out a writable place") from None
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
    from fusionloc.citymodel import read_raw
    from fusionloc.citymodel.raw import build_mesh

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
    track_project = np.asarray(track_local, float)[:, :2] + origin[:2]
    for t in chosen:
        f = folder / t["file"]
        raw = read_raw(f, lod_hint=lod)
        _buildings_near(raw, track_project, project_crs, source_crs, radius_m)
        if not raw.polygons and not raw.chunks:
            continue
        try:
            m = build_mesh(raw, lod, generalize_to_lod2=generalize_to_lod2, source_crs=source_crs,
                           project_crs=project_crs, origin=origin)[0]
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


class TileWindow:
    """The tiles around a moving position: loaded as the drive comes within ``radius_m`` of them, dropped once
    it is ``radius_m + margin_m`` away, so memory follows the neighbourhood, not the length of the drive."""

    def __init__(self, path, radius_m: float, *, lod: int | None, project_crs, origin, source_crs=None,
                 margin_m: float | None = None):
        from fusionloc import geo

        self.index, self.folder = read_index(path)
        self.path = path
        self.radius_m = float(radius_m)
        self.margin_m = self.radius_m / 2 if margin_m is None else float(margin_m)
        self.lod, self.source_crs = lod, source_crs
        self.project_crs = project_crs or self.index.get("crs")
        self.origin = np.asarray(origin, float).reshape(3)
        src, dst = geo.parse_srs(self.project_crs), geo.parse_srs(self.index.get("crs") or self.project_crs)
        self._to_index = None if geo.crs_name(src) == geo.crs_name(dst) else (src, dst)
        self.loaded: dict[str, SemanticMesh] = {}
        self._mesh: SemanticMesh | None = None

    def _index_xy(self, position_local) -> np.ndarray:
        from fusionloc import geo

        p = np.asarray(position_local, float).reshape(-1)[:3].copy()
        p = np.concatenate([p, np.zeros(3 - len(p))]) + self.origin
        if self._to_index is not None:
            p = geo.transform_points(p[None], *self._to_index, self.path)[0]
        return p[None, :2]

    def update(self, position_local) -> bool:
        """Load the tiles now within reach and drop those left behind; True when the tile set changed."""
        from fusionloc.citymodel import load_city_model

        xy = self._index_xy(position_local)
        want = {t["file"] for t in tiles_near(self.index, xy, self.radius_m)}
        keep = {t["file"] for t in tiles_near(self.index, xy, self.radius_m + self.margin_m)}
        new, gone = want - set(self.loaded), set(self.loaded) - keep
        for f in gone:
            del self.loaded[f]
        for f in sorted(new):
            try:
                self.loaded[f] = load_city_model(self.folder / f, lod=self.lod, source_crs=self.source_crs,
                                                 project_crs=self.project_crs, origin=self.origin)
            except InputError as e:
                if "has no surfaces at LoD" not in str(e):
                    raise
                self.loaded[f] = SemanticMesh.empty(self.project_crs, self.origin)
        if new or gone:
            self._mesh = None
        return bool(new or gone)

    @property
    def mesh(self) -> SemanticMesh:
        """The loaded tiles as one mesh (rebuilt only after a change)."""
        if self._mesh is None:
            self._mesh = SemanticMesh.concatenate([self.loaded[f] for f in sorted(self.loaded)])
        return self._mesh


class WindowCamera:
    """A virtual camera over a ``TileWindow`` for the frame loop: ``follow(position)`` before a frame moves the
    window and, when its tiles changed, makes a new camera of the tiles held; every other attribute is the
    current camera's.  ``held`` / ``dropped`` count the tiles held at most and let go of."""

    def __init__(self, window: TileWindow, make_camera=None):
        if make_camera is None:
            from fusionloc.render import VirtualCamera as make_camera
        self.window = window
        self._make_camera = make_camera
        self._camera = None
        self.held = 0
        self.dropped = 0

    def follow(self, position_local) -> None:
        before = set(self.window.loaded)
        changed = self.window.update(position_local)
        self.dropped += len(before - set(self.window.loaded))
        self.held = max(self.held, len(self.window.loaded))
        if changed or self._camera is None:
            mesh = self.window.mesh
            if mesh.n_triangles == 0:
                raise InputError(self.window.path, f"no tile within {self.window.radius_m:g} m of the drive at "
                                 f"{np.round(np.asarray(position_local, float)[:2], 1).tolist()} (local frame)")
            self._camera = self._make_camera(mesh)

    def __getattr__(self, name):
        camera = self.__dict__.get("_camera")
        if camera is None:
            raise AttributeError(f"WindowCamera.{name}: follow(position) first")
        return getattr(camera, name)

    @staticmethod
    def for_model(path, radius_m: float, *, lod: int | None, project_crs, origin, source_crs=None
                  ) -> WindowCamera | None:
        """The window camera of a tile folder / index; None for a single model file (loaded whole)."""
        if not is_tiled(path):
            return None
        return WindowCamera(TileWindow(path, radius_m, lod=lod, project_crs=project_crs, origin=origin,
                                       source_crs=source_crs))
