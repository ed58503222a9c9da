"""Coordinate reference systems: srsName strings -> pyproj CRS, transforms to the project CRS, the local frame.

City models name their CRS in many spellings: ``EPSG:25832``, OGC URNs (``urn:ogc:def:crs:EPSG::25832``, with or
without a version, ``urn:ogc:def:crs,crs:EPSG::25832,crs:EPSG::7837`` for compound CRS), OGC http URIs and the
German AdV names (``urn:adv:crs:ETRS89_UTM32*DE_DHHN92_NH``, or the same without the ``urn:adv:crs:``
prefix).  :func:`parse_srs` maps all of them to a ``pyproj.CRS``; :func:`crs_name` gives the short "EPSG:a+b"
string stored in ``SemanticMesh.crs``.

DHDN (Gauss-Krüger) to ETRS89 goes through the AdV's NTv2 grid BETA2007 where PROJ can find it (pyproj's data
directory, ``$FUSIONLOC_PROJ_GRIDS``, ``$PROJ_DATA`` or Debian's ``/usr/share/proj`` from the proj-data package),
else through the EPSG's Helmert parameters; :func:`datum_shift_note` says which (docs/crs.md: the accuracies).
"""

from __future__ import annotations

import os
import re
import warnings
from functools import lru_cache
from pathlib import Path

import numpy as np
from pyproj import CRS, Transformer
from pyproj.exceptions import CRSError

from fusionloc.errors import InputError

# AdV (German surveying authorities) CRS names -> EPSG codes.  Horizontal and vertical parts are joined by '*'.
_ADV_VERTICAL = {
    "DE_DHHN92_NH": 5783,
    "DE_DHN92_NH": 5783,     # the spelling of the Bavarian LoD2 and the OGC's CityGML 3.0 Munich example
    "DE_DHHN2016_NH": 7837,
    "DE_DHN2016_NH": 7837,
    "DE_DHHN85_NOH": 5784,   # DHHN85 normal-orthometric heights (old West German network)
    "DE_DHHN12_NOH": 7699,   # heights above NN in the DHHN12
    "DE_NN_NOH": 7699,
    "DE_NN": 7699,
}
_ADV_HORIZONTAL_FIXED = {
    "ETRS89_LAT-LON": 4258,
    "ETRS89_GEO": 4258,
    "ETRS89_X-Y-Z": 4936,
    "DE_DHDN_LAT-LON": 4314,
}
# state realisations (DE_DHDN_3GK4_BY120, ..._BW100) are read as plain DHDN: the datum shift then costs ~1 m
_ADV_GK = re.compile(r"^(?:DE_)?DHDN_3GK([2-5])(?:_[A-Z]{2}\d*)?$")
_ADV_NAME = re.compile(r"^(?:DE_)?(?:ETRS89|DHDN|DHHN|DHN|NN)[\w-]*(?:\*DE_[\w-]+)?$", re.IGNORECASE)
_ADV_UTM = re.compile(r"^(?:DE_)?ETRS89_UTM(3[1-3])$")

_EPSG_CODE = re.compile(r"EPSG(?::[\d.]*)?:+(\d+)$", re.IGNORECASE)
_HTTP_EPSG = re.compile(r"opengis\.net/def/crs/EPSG/[^/]*/(\d+)", re.IGNORECASE)
_GML_SRS_EPSG = re.compile(r"epsg\.xml#(\d+)$", re.IGNORECASE)


def _adv_part(part: str) -> int | None:
    p = part.strip().upper()
    if p in _ADV_VERTICAL:
        return _ADV_VERTICAL[p]
    if p in _ADV_HORIZONTAL_FIXED:
        return _ADV_HORIZONTAL_FIXED[p]
    m = _ADV_GK.match(p)
    if m:
        return 31464 + int(m.group(1))  # GK2 -> 31466 ... GK5 -> 31469
    m = _ADV_UTM.match(p)
    if m:
        return 25800 + int(m.group(1))
    return None


def _codes_from_srs(srs: str) -> list[int] | None:
    """EPSG codes named by ``srs`` (one, or two for a compound CRS), or None if the spelling is not known."""
    s = srs.strip()
    low = s.lower()
    if low.startswith("urn:adv:crs:") or _ADV_NAME.match(s):
        parts = s[len("urn:adv:crs:"):].split("*") if low.startswith("urn:adv:crs:") else s.split("*")
        codes = [_adv_part(p) for p in parts]
        return None if any(c is None for c in codes) else codes  # type: ignore[return-value]
    if low.startswith("urn:ogc:def:crs,") or low.startswith("urn:x-ogc:def:crs,"):
        # compound URN: urn:ogc:def:crs,crs:EPSG::25832,crs:EPSG::7837 (versions allowed: crs:EPSG:7.7:31468)
        codes = []
        for part in s.split(",")[1:]:
            m = _EPSG_CODE.search(part.strip())
            if not m:
                return None
            codes.append(int(m.group(1)))
        return codes or None
    if "crs-compound" in low:
        codes = [int(c) for c in _HTTP_EPSG.findall(s)]
        return codes or None
    for rx in (_HTTP_EPSG, _GML_SRS_EPSG):
        m = rx.search(s)
        if m:
            return [int(m.group(1))]
    m = _EPSG_CODE.search(s)
    if m:
        return [int(m.group(1))]
    return None


@lru_cache(maxsize=64)
def _crs_from_codes(codes: tuple[int, ...]) -> CRS:
    return CRS("EPSG:" + "+".join(str(c) for c in codes))


def parse_srs(srs, path="<input>") -> CRS:
    """A pyproj CRS for an srsName / referenceSystem string (or a CRS, or an EPSG integer).

    Raises InputError naming ``path`` when the name is unknown.
    """
    if isinstance(srs, CRS):
        return srs
    if isinstance(srs, (int, np.integer)):
        srs = f"EPSG:{int(srs)}"
    if not isinstance(srs, str) or not srs.strip():
        raise InputError(path, f"empty or invalid CRS name {srs!r}")
    codes = _codes_from_srs(srs)
    try:
        if codes is not None:
            return _crs_from_codes(tuple(codes))
        if srs.lower().startswith("urn:adv:"):
            raise CRSError("unknown AdV name")
        return CRS.from_user_input(srs)
    except CRSError:
        raise InputError(path, f"unknown CRS (srsName) {srs!r}; give the CRS with --source-crs or source_crs "
                               f"in the configuration (e.g. EPSG:25832)") from None


def crs_name(crs: CRS) -> str:
    """Short, re-parsable name: 'EPSG:25832', 'EPSG:31468+5783', else the CRS's own string."""
    code = crs.to_epsg(min_confidence=90)
    if code is not None:
        return f"EPSG:{code}"
    if crs.is_compound and len(crs.sub_crs_list) == 2:
        codes = [c.to_epsg(min_confidence=90) for c in crs.sub_crs_list]
        if all(c is not None for c in codes):
            return "EPSG:" + "+".join(str(c) for c in codes)
    return crs.to_string()


def utm_crs_for(lon_deg: float, lat_deg: float) -> CRS:
    """The WGS 84 UTM zone containing (lon, lat) (degrees)."""
    zone = int(np.floor((lon_deg + 180.0) / 6.0)) % 60 + 1
    return CRS(f"EPSG:{(32600 if lat_deg >= 0 else 32700) + zone}")


def true_north_azimuth_deg(crs: CRS, lon_deg, lat_deg) -> np.ndarray:
    """Where true north points in ``crs``'s grid: degrees clockwise from grid north at each (lon, lat), i.e. minus
    the meridian convergence; a heading from true north plus this is the heading from grid north.  From the
    transform of a 1 m step north, so it holds for any projected CRS pyproj knows (datum shifts included)."""
    lon, lat = np.atleast_1d(np.asarray(lon_deg, float)), np.atleast_1d(np.asarray(lat_deg, float))
    tr = transformer(parse_srs("EPSG:4326"), crs)
    x0, y0 = tr.transform(lon, lat)
    x1, y1 = tr.transform(lon, lat + 1.0 / 111_000.0)
    return np.degrees(np.arctan2(np.asarray(x1) - x0, np.asarray(y1) - y0))


def is_geographic(crs: CRS) -> bool:
    horizontal = crs.sub_crs_list[0] if crs.is_compound else crs
    return bool(horizontal.is_geographic)


def lat_first(crs: CRS) -> bool:
    """True for geographic CRS whose official axis order is latitude first (EPSG:4326, 4258, 4979 ...).

    GML writes coordinates in the CRS's own axis order; projected CRS are left alone because German GK/UTM files
    write easting first whatever the EPSG order says."""
    if not is_geographic(crs):
        return False
    horizontal = crs.sub_crs_list[0] if crs.is_compound else crs
    axes = horizontal.axis_info
    return bool(axes) and axes[0].direction.lower() == "north"


#: file names PROJ knows the AdV's DHDN -> ETRS89 grid by (the NTv2 original and the PROJ-data GeoTIFF)
DHDN_GRID_FILES = ("BETA2007.gsb", "de_adv_BETA2007.tif")


def _grid_search_dirs() -> list[Path]:
    dirs = [Path(p) for p in os.environ.get("FUSIONLOC_PROJ_GRIDS", "").split(os.pathsep) if p]
    for var in ("PROJ_DATA", "PROJ_LIB"):
        dirs += [Path(p) for p in os.environ.get(var, "").split(os.pathsep) if p]
    from pyproj.datadir import get_data_dir, get_user_data_dir

    dirs += [Path(get_data_dir()), Path(get_user_data_dir()), Path("/usr/share/proj"), Path("/usr/local/share/proj")]
    return dirs


@lru_cache(maxsize=1)
def dhdn_grid() -> Path | None:
    """The BETA2007 grid file, its folder added to PROJ's search path; None where no folder holds it."""
    from pyproj.datadir import append_data_dir, get_data_dir

    for d in _grid_search_dirs():
        for name in DHDN_GRID_FILES:
            if (d / name).is_file():
                if str(d) not in get_data_dir().split(os.pathsep):
                    append_data_dir(str(d))
                return d / name
    return None


def _is_dhdn(crs: CRS) -> bool:
    horizontal = crs.sub_crs_list[0] if crs.is_compound else crs
    datum = horizontal.datum
    return datum is not None and "Deutsches Hauptdreiecksnetz" in datum.name


@lru_cache(maxsize=64)
def _missing_grids(src_wkt: str, dst_wkt: str) -> tuple[str, ...]:
    from pyproj.transformer import TransformerGroup

    dhdn_grid()
    group = TransformerGroup(CRS.from_wkt(src_wkt), CRS.from_wkt(dst_wkt), always_xy=True)
    return tuple(g.short_name for op in group.unavailable_operations for g in op.grids if not g.available)


def datum_shift_note(src: CRS, dst: CRS) -> str | None:
    """A warning where PROJ shifts the DHDN datum without the AdV grid (None where nothing is lost)."""
    if _is_dhdn(src) == _is_dhdn(dst):
        return None
    if not any("BETA2007" in g for g in _missing_grids(src.to_wkt(), dst.to_wkt())):
        return None
    return ("DHDN -> ETRS89 by the EPSG's Helmert parameters (1 m per the EPSG, 3 m outside the regional fits; "
            "docs/crs.md): the AdV's grid BETA2007 was not found; apt-get install proj-data, or name a folder "
            "holding BETA2007.gsb in FUSIONLOC_PROJ_GRIDS")


@lru_cache(maxsize=64)
def _transformer(src_wkt: str, dst_wkt: str) -> Transformer:
    dhdn_grid()  # before the first transformer, so that PROJ sees the grid folder
    with warnings.catch_warnings():  # a missing grid is counted by datum_shift_note, not printed by pyproj
        warnings.filterwarnings("ignore", message="Best transformation is not available")
        return Transformer.from_crs(CRS.from_wkt(src_wkt), CRS.from_wkt(dst_wkt), always_xy=True)


def transformer(src: CRS, dst: CRS) -> Transformer:
    """A cached pyproj transformer src -> dst, x/y in easting/northing (lon/lat) order."""
    return _transformer(src.to_wkt(), dst.to_wkt())


def transform_points(xyz: np.ndarray, src: CRS, dst: CRS, path="<input>") -> np.ndarray:
    """(N,3) coordinates from ``src`` to ``dst``, heights included; identity when the CRS are equal."""
    xyz = np.asarray(xyz, dtype=np.float64)
    if len(xyz) == 0 or src == dst:
        return xyz.copy()
    x, y, z = transformer(src, dst).transform(xyz[:, 0], xyz[:, 1], xyz[:, 2])
    out = np.column_stack([x, y, z])
    if not np.all(np.isfinite(out)):
        raise InputError(path, f"coordinates cannot be transformed from {crs_name(src)} to {crs_name(dst)} "
                               f"(outside the CRS's area?)")
    return out


def default_project_crs(src: CRS, xyz: np.ndarray | None = None) -> CRS:
    """The file's own CRS, or the UTM zone at the data's centre if that CRS is geographic (degrees)."""
    if not is_geographic(src):
        return src
    if xyz is None or len(xyz) == 0:
        raise ValueError("a geographic CRS needs coordinates to pick a UTM zone")
    lon, lat = transformer(src, CRS("EPSG:4326")).transform(float(np.median(xyz[:, 0])),
                                                            float(np.median(xyz[:, 1])))
    return utm_crs_for(lon, lat)


def local_origin(xyz: np.ndarray) -> np.ndarray:
    """The default local-frame origin: the bounding-box minimum rounded down to whole metres (float64)."""
    return np.floor(np.min(np.asarray(xyz, np.float64), axis=0))
