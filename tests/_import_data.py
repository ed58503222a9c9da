"""Test data for the importers: a one-building CityJSON model and JPEGs with the EXIF a phone writes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from pyproj import Transformer

CRS = "EPSG:25832"
BUILDING_LO = np.array([691010.0, 5335010.0, 520.0])  # one 10 m cube, its ground at 520 m
TO_LATLON = Transformer.from_crs(CRS, "EPSG:4326", always_xy=True)
TO_UTM = Transformer.from_crs("EPSG:4326", CRS, always_xy=True)


def write_cube_model(path: Path, lo=BUILDING_LO, size: float = 10.0) -> Path:
    """A CityJSON 2.0 file with one cubic building (walls, roof, ground) in EPSG:25832."""
    corners = [[dx, dy, dz] for dz in (0, 1) for dy in (0, 1) for dx in (0, 1)]
    verts = [[int(round(c * size * 1000)) for c in v] for v in corners]
    faces = [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [1, 3, 7, 5], [3, 2, 6, 7], [2, 0, 4, 6]]
    kinds = ["GroundSurface", "RoofSurface"] + ["WallSurface"] * 4
    cj = {"type": "CityJSON", "version": "2.0",
          "transform": {"scale": [0.001, 0.001, 0.001], "translate": list(map(float, lo))},
          "metadata": {"referenceSystem": "https://www.opengis.net/def/crs/EPSG/0/25832"},
          "CityObjects": {"cube": {"type": "Building", "geometry": [{
              "type": "MultiSurface", "lod": "2", "boundaries": [[f] for f in faces],
              "semantics": {"surfaces": [{"type": k} for k in kinds], "values": list(range(6))}}]}},
          "vertices": verts}
    path.write_text(json.dumps(cj))
    return path


def write_photo(path: Path, rgb: np.ndarray, **kw) -> Path:
    """A JPEG with the EXIF a phone writes (see fusionloc.datasets.importers.geotag)."""
    from fusionloc.datasets.importers.geotag import write_geotagged_jpeg

    return write_geotagged_jpeg(path, rgb, **kw)


def noise_image(w=600, h=400, seed=0):
    rng = np.random.default_rng(seed)
    return rng.integers(0, 255, (h, w, 3), dtype=np.uint8)


# photo positions beside the building (EPSG:25832, heights ~ ground + eye height)
POINTS = np.array([[691000.0, 5335000.0, 521.6], [691004.25, 5335001.5, 521.4], [691008.5, 5335003.0, 521.7]])
