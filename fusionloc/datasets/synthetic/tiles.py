"""The synthetic city written as tiles, the way states publish theirs: one file per square of the grid."""

from __future__ import annotations

import gzip
import shutil
from pathlib import Path

import numpy as np


def _centre(b) -> np.ndarray:
    pts = np.concatenate([p.outer for s in b.surfaces for p in s.polygons])
    return pts.mean(axis=0)


def write_tiles(folder, buildings, *, crs: str | None, origin, tile_size_m: float = 250.0,
                fmt: str = "citygml", compress: bool = False) -> list[Path]:
    """Write ``buildings`` (BuildingGeometry, local frame) as tiles of ``tile_size_m`` squares (by the building's
    centre in project-CRS coordinates) into ``folder``; fmt "citygml" or "cityjson"; returns the files."""
    from fusionloc.citymodel.writers import write_citygml, write_cityjson

    if fmt not in ("citygml", "cityjson"):
        raise ValueError(f"fmt must be 'citygml' or 'cityjson', not {fmt!r}")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    origin = np.asarray(origin, float)
    groups: dict[tuple[int, int], list] = {}
    for b in buildings:
        c = _centre(b) + origin
        groups.setdefault((int(np.floor(c[0] / tile_size_m)), int(np.floor(c[1] / tile_size_m))), []).append(b)
    files = []
    for (ix, iy), bs in sorted(groups.items()):
        name = f"tile_{ix}_{iy}" + (".gml" if fmt == "citygml" else ".city.json")
        path = folder / name
        (write_citygml if fmt == "citygml" else write_cityjson)(path, bs, crs=crs, origin=origin)
        if compress:
            with open(path, "rb") as f, gzip.open(str(path) + ".gz", "wb", compresslevel=6) as g:
                shutil.copyfileobj(f, g)
            path.unlink()
            path = Path(str(path) + ".gz")
        files.append(path)
    return files


# ------------------------------------------------------------------------------------------- a city-wide grid
def _box_building(bid: str, x0: float, y0: float, w: float, d: float, h: float):
    """A LoD2 flat-roofed block building: ground, roof and four walls, outward-facing."""
    from fusionloc.datasets.synthetic.geom import BuildingGeometry, Polygon, Surface
    from fusionloc.types import SurfaceClass

    c = np.array([[x0, y0], [x0 + w, y0], [x0 + w, y0 + d], [x0, y0 + d]])
    lo, hi = np.column_stack([c, np.zeros(4)]), np.column_stack([c, np.full(4, h)])
    surfaces = [Surface(SurfaceClass.GROUND, [Polygon(lo[::-1].copy())], f"{bid}_g"),
                Surface(SurfaceClass.ROOF, [Polygon(hi)], f"{bid}_r")]
    for k in range(4):
        j = (k + 1) % 4
        surfaces.append(Surface(SurfaceClass.WALL, [Polygon(np.array([lo[k], lo[j], hi[j], hi[k]]))], f"{bid}_w{k}"))
    return BuildingGeometry(bid, 2, surfaces, attributes={"measuredHeight": round(h, 2)})


def grid_city(extent_m: float, *, block_m: float = 100.0, street_m: float = 20.0, per_side: int = 2,
              seed: int = 0) -> list:
    """A city of ``extent_m`` x ``extent_m``: square blocks of ``block_m`` (streets of ``street_m`` between
    them) with ``per_side`` x ``per_side`` LoD2 buildings each, heights 8-30 m; local frame, x/y >= 0."""
    rng = np.random.default_rng(seed)
    n = int(extent_m // block_m)
    lot = (block_m - street_m) / per_side
    out = []
    for i in range(n):
        for j in range(n):
            for a in range(per_side):
                for b in range(per_side):
                    w, d = rng.uniform(0.6, 0.95, 2) * lot
                    x0 = i * block_m + street_m + a * lot + (lot - w) / 2
                    y0 = j * block_m + street_m + b * lot + (lot - d) / 2
                    out.append(_box_building(f"b_{i}_{j}_{a}{b}", x0, y0, w, d, float(rng.uniform(8.0, 30.0))))
    return out


def grid_street_track(length_m: float, *, block_m: float = 100.0, street_m: float = 20.0,
                      step_m: float = 1.0) -> np.ndarray:
    """(N,3) a drive of ``length_m`` along the streets of :func:`grid_city`: east along the second street,
    north at the next crossing, and so on (a staircase), at 1.5 m above ground."""
    half = street_m / 2
    pts, pos, heading, s = [np.array([half, block_m + half])], np.array([half, block_m + half]), 0, 0.0
    legs = [np.array([1.0, 0.0]), np.array([0.0, 1.0])]
    leg_m = 5 * block_m
    while s < length_m:
        run = min(leg_m, length_m - s)
        pos = pos + legs[heading] * run
        pts.append(pos)
        s += run
        heading ^= 1
    pts = np.array(pts)
    seg = [pts[0][None]]
    for a, b in zip(pts[:-1], pts[1:]):
        k = max(int(np.ceil(np.linalg.norm(b - a) / step_m)), 1)
        seg.append(a + (b - a) * (np.arange(1, k + 1)[:, None] / k))
    xy = np.concatenate(seg)
    return np.column_stack([xy, np.full(len(xy), 1.5)])
