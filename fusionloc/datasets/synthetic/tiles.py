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
