"""City models in: CityGML 1.0/2.0/3.0, CityJSON 1.0/1.1/2.0 (+ CityJSONSeq), OBJ and PLY -> one SemanticMesh.

``load_city_model`` is the one entry point; ``model_stats`` returns the mesh together with the summary that
``fusionloc model info`` prints.
"""

from __future__ import annotations

from pathlib import Path

from fusionloc.citymodel.raw import ModelStats, RawModel, build_mesh, summarize_mesh
from fusionloc.errors import ConfigError, InputError
from fusionloc.types import SemanticMesh

__all__ = ["load_city_model", "model_stats", "read_raw", "summarize_mesh", "ModelStats"]


def _sniff(path: Path) -> str:
    from fusionloc.citymodel._io import GZIP_ERRORS, base_name, open_binary

    name = base_name(path)
    if name.endswith((".gml", ".xml", ".citygml")):
        return "citygml"
    if name.endswith((".jsonl", ".city.jsonl")):
        return "cityjsonseq"
    if name.endswith(".json"):
        return "cityjson"
    if name.endswith(".obj"):
        return "obj"
    if name.endswith(".ply"):
        return "ply"
    try:
        with open_binary(path) as f:
            head = f.read(4096).lstrip()
    except GZIP_ERRORS as e:
        raise InputError(path, f"broken gzip file ({e})") from None
    if head.startswith(b"<"):
        return "citygml"
    if head.startswith(b"{"):
        first = head.split(b"\n", 1)[0]
        return "cityjsonseq" if b'"CityJSON"' in first and first.rstrip().endswith(b"}") and b"\n" in head \
            else "cityjson"
    if head.startswith(b"ply"):
        return "ply"
    raise InputError(path, "unknown city-model format (expected CityGML .gml/.xml, CityJSON .json/.jsonl, "
                           ".obj or .ply)")


def read_raw(path, lod_hint: int | None = None) -> RawModel:
    """Parse a city-model file into the readers' intermediate form (no triangulation, no CRS transform)."""
    path = Path(path)
    if path.is_dir():
        raise InputError(path, "a folder, not a model file (a folder of tiles: `fusionloc model index` it, and "
                               "give the folder as the drive's model)")
    if not path.is_file():
        raise InputError(path, "file not found")
    kind = _sniff(path)
    if kind == "citygml":
        from fusionloc.citymodel.citygml import read_citygml
        return read_citygml(path)
    if kind in ("cityjson", "cityjsonseq"):
        from fusionloc.citymodel.cityjson import read_cityjson
        return read_cityjson(path, seq=kind == "cityjsonseq")
    from fusionloc.citymodel.meshfile import read_mesh_file
    return read_mesh_file(path, lod_hint=lod_hint)


def check_given_crs(source_crs=None, project_crs=None, metres: bool = True) -> None:
    """ConfigError for a given source or project CRS that pyproj does not know, or with ``metres`` a geographic
    project CRS (the ray caster and the fusion work in metres), before a large file is read."""
    from pyproj.exceptions import CRSError

    from fusionloc import geo

    for what, name in (("source CRS", source_crs), ("project CRS", project_crs)):
        if name is None:
            continue
        try:
            crs = geo.parse_srs(name)
        except (InputError, CRSError):
            raise ConfigError(f"the {what} {name!r} is not a CRS pyproj knows; give e.g. EPSG:25832") from None
        if metres and what == "project CRS" and geo.is_geographic(crs):
            raise ConfigError(f"the {what} {name!r} is geographic (degrees); give a projected CRS in metres, "
                              f"e.g. the UTM zone of the area (EPSG:326NN) or the model's own CRS")


def model_stats(path, lod: int | None = None, *, generalize_to_lod2: bool = False, source_crs=None,
                project_crs=None, origin=None, describe_without_crs: bool = False) -> tuple[SemanticMesh, ModelStats]:
    """The mesh and its summary (buildings, triangles per class, openings, LoDs, CRS, bbox).

    describe_without_crs: a file that names no CRS (and no source_crs given) is described in its own
    coordinates with crs None instead of refused."""
    check_given_crs(source_crs, project_crs, metres=False)  # a mesh may be in degrees; a render or run may not
    raw = read_raw(path, lod_hint=lod)
    return build_mesh(raw, lod, generalize_to_lod2=generalize_to_lod2, source_crs=source_crs,
                      project_crs=project_crs, origin=origin, describe_without_crs=describe_without_crs)


def load_city_model(path, lod: int | None = None, *, generalize_to_lod2: bool = False, source_crs=None,
                    project_crs=None, origin=None) -> SemanticMesh:
    """Read a city model into a SemanticMesh in the local frame of ``project_crs``.

    lod: None = the highest LoD each building has; N = LoD N, or a building's best lower LoD where it lacks N
        (BuildingParts choose on their own; BuildingParts are merged into their Building's id).
    generalize_to_lod2: LoD3 buildings lose windows, doors and installations and their wall holes are closed
        (those triangles get tri_lod 2), so LoD2 and LoD3 can be compared on the same buildings; with lod=2 the
        LoD3 geometry is taken where a building has it.
    source_crs: the CRS for coordinates whose file names none, or names one that is unknown (a known srsName in
        the file wins).
    project_crs: the output CRS (default: the file's, or its UTM zone if the file is geographic).
    origin: (3,) float64 local-frame origin in project_crs (default: bounding-box minimum rounded to 1 m).
    Raises InputError (one line naming the file) on malformed/unsafe files, unknown CRS, or an empty model.
    """
    return model_stats(path, lod, generalize_to_lod2=generalize_to_lod2, source_crs=source_crs,
                       project_crs=project_crs, origin=origin)[0]
