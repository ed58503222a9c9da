"""OBJ and PLY triangle meshes as city models.

Meshes carry no CRS (give ``source_crs``) and no LoD (taken from a "LoD<n>" in the file name, else the ``lod``
asked for, else 2).  Classes come from names where the names reveal them: OBJ group/object/material names
containing "wall", "roof", "ground", "window", ... ; PLY per-face integer properties ``class``/``label``/
``semantic`` holding SurfaceClass values.  Anything else is OTHER.  OBJ ``o`` objects (else groups whose name
is no class) become buildings.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from fusionloc.citymodel.raw import RawModel, RawTriangles
from fusionloc.citymodel.triangulate import triangulate_polygon
from fusionloc.errors import InputError
from fusionloc.types import SurfaceClass

_NAME_CLASSES = [  # order matters: "roof window" is a window, "wall door" a door
    ("window", SurfaceClass.WINDOW), ("door", SurfaceClass.DOOR), ("installation", SurfaceClass.INSTALLATION),
    ("ceiling", SurfaceClass.OUTER_CEILING), ("outerfloor", SurfaceClass.OUTER_FLOOR),
    ("closure", SurfaceClass.CLOSURE), ("roof", SurfaceClass.ROOF), ("wall", SurfaceClass.WALL),
    ("ground", SurfaceClass.GROUND), ("floor", SurfaceClass.GROUND),
]


def class_from_name(name: str | None) -> SurfaceClass:
    if not name:
        return SurfaceClass.OTHER
    low = re.sub(r"[^a-z]", "", name.lower())
    for key, cls in _NAME_CLASSES:
        if key in low:
            return cls
    return SurfaceClass.OTHER


def _lod_from_name(path: Path, lod_hint: int | None) -> int:
    m = re.search(r"lod[_-]?([0-3])", path.name, re.IGNORECASE)
    if m:
        return int(m.group(1))
    return int(lod_hint) if lod_hint is not None else 2


def _read_obj(path: Path, raw: RawModel, lod: int) -> None:
    verts: list[list[float]] = []
    tris: list[tuple[int, int, int]] = []
    tcls: list[int] = []
    tbld: list[int] = []
    tsrf: list[str] = []
    obj_name = group = material = None
    bindex: dict[str, int] = {}
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            for lineno, line in enumerate(f, 1):
                if not line or line[0] == "#":
                    continue
                parts = line.split()
                if not parts:
                    continue
                key = parts[0]
                if key == "v":
                    verts.append([float(parts[1]), float(parts[2]), float(parts[3])])
                elif key == "f":
                    n = len(verts)
                    idx = []
                    for p in parts[1:]:
                        i = int(p.split("/", 1)[0])
                        idx.append(i - 1 if i > 0 else n + i)
                    if len(idx) < 3 or min(idx) < 0 or max(idx) >= n:
                        raise InputError(path, f"line {lineno}: a face refers to a vertex that does not exist")
                    cls = class_from_name(material)
                    if cls == SurfaceClass.OTHER:
                        cls = class_from_name(group)
                    if cls == SurfaceClass.OTHER:
                        cls = class_from_name(obj_name)
                    bname = obj_name if obj_name else (group if group and class_from_name(group) ==
                                                       SurfaceClass.OTHER else None)
                    b = -1
                    if bname is not None:
                        b = bindex.get(bname)
                        if b is None:
                            b = bindex[bname] = raw.add_building(bname)
                    surface = group or obj_name or material or "mesh"
                    if len(idx) == 3:
                        faces = [tuple(idx)]
                    else:
                        res = triangulate_polygon(np.asarray([verts[i] for i in idx]))
                        if res is None:
                            raw.warnings["degenerate faces skipped"] += 1
                            continue
                        faces = [tuple(idx[j] for j in t) for t in res[1]]
                    for t in faces:
                        tris.append(t)
                        tcls.append(int(cls))
                        tbld.append(b)
                        tsrf.append(surface)
                elif key == "o":
                    obj_name = " ".join(parts[1:]) or None
                elif key == "g":
                    group = " ".join(parts[1:]) or None
                elif key == "usemtl":
                    material = " ".join(parts[1:]) or None
    except (ValueError, IndexError):
        raise InputError(path, f"line {lineno}: malformed OBJ line {line.strip()[:60]!r}") from None
    if tris:
        raw.chunks.append(RawTriangles(vertices=np.asarray(verts, np.float64), triangles=np.asarray(tris),
                                       tri_class=np.asarray(tcls, np.uint8), tri_building=np.asarray(tbld, np.int32),
                                       tri_surface=tsrf, lod=lod))


_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def _read_ply(path: Path, raw: RawModel, lod: int) -> None:
    """A small PLY reader (ascii / binary little and big endian): vertex x y z, face vertex_indices, face class."""
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply":
            raise InputError(path, "not a PLY file")
        fmt = None
        elements: list[list] = []  # [name, count, [(prop name, dtype | (count dtype, item dtype))]]
        while True:
            line = f.readline()
            if not line:
                raise InputError(path, "the PLY header has no end_header")
            w = line.decode("ascii", "replace").split()
            if not w or w[0] in ("comment", "obj_info"):
                continue
            if w[0] == "format":
                fmt = w[1]
            elif w[0] == "element":
                elements.append([w[1], int(w[2]), []])
            elif w[0] == "property":
                try:
                    if w[1] == "list":
                        elements[-1][2].append((w[4], (_PLY_TYPES[w[2]], _PLY_TYPES[w[3]])))
                    else:
                        elements[-1][2].append((w[2], _PLY_TYPES[w[1]]))
                except (KeyError, IndexError):
                    raise InputError(path, f"unsupported PLY property line {line.strip()!r}") from None
            elif w[0] == "end_header":
                break
        body = f.read()
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InputError(path, f"unsupported PLY format {fmt!r}")
    end = "<" if fmt == "binary_little_endian" else ">"
    data: dict[str, dict] = {}
    tokens = body.split() if fmt == "ascii" else None
    pos = 0
    try:
        for name, count, props in elements:
            cols: dict[str, list] = {p: [] for p, _ in props}
            has_list = any(isinstance(t, tuple) for _, t in props)
            if fmt != "ascii" and not has_list:
                dt = np.dtype([(p, end + t) for p, t in props])
                arr = np.frombuffer(body, dtype=dt, count=count, offset=pos)
                pos += dt.itemsize * count
                data[name] = {p: arr[p] for p, _ in props}
                continue
            for _ in range(count):
                for p, t in props:
                    if isinstance(t, tuple):
                        if tokens is not None:
                            n = int(tokens[pos])
                            pos += 1
                            cols[p].append([float(x) for x in tokens[pos:pos + n]])
                            pos += n
                        else:
                            cdt, idt = np.dtype(end + t[0]), np.dtype(end + t[1])
                            n = int(np.frombuffer(body, cdt, 1, pos)[0])
                            pos += cdt.itemsize
                            cols[p].append(np.frombuffer(body, idt, n, pos).tolist())
                            pos += idt.itemsize * n
                    else:
                        if tokens is not None:
                            cols[p].append(float(tokens[pos]))
                            pos += 1
                        else:
                            dt = np.dtype(end + t)
                            cols[p].append(np.frombuffer(body, dt, 1, pos)[0])
                            pos += dt.itemsize
            data[name] = cols
    except (IndexError, ValueError):
        raise InputError(path, "the PLY body is shorter than its header says (truncated?)") from None
    vx = data.get("vertex")
    fc = data.get("face")
    if not vx or not fc:
        raise InputError(path, "the PLY file has no vertex or face element")
    V = np.column_stack([np.asarray(vx[k], np.float64) for k in ("x", "y", "z")])
    key = "vertex_indices" if "vertex_indices" in fc else "vertex_index"
    faces = fc.get(key)
    if faces is None:
        raise InputError(path, "the PLY faces have no vertex_indices")
    cls_key = next((k for k in ("class", "label", "semantic", "surface_class") if k in fc), None)
    tris, tcls = [], []
    for i, fidx in enumerate(faces):
        fidx = [int(x) for x in fidx]
        c = int(fc[cls_key][i]) if cls_key else 0
        c = c if c in SurfaceClass._value2member_map_ else 0
        for k in range(1, len(fidx) - 1):  # fan: PLY faces from mesh tools are convex
            tris.append((fidx[0], fidx[k], fidx[k + 1]))
            tcls.append(c)
    T = np.asarray(tris, np.int64).reshape(-1, 3)
    if len(T) and (T.min() < 0 or T.max() >= len(V)):
        raise InputError(path, "a face refers to a vertex that does not exist")
    if len(T):
        raw.chunks.append(RawTriangles(vertices=V, triangles=T, tri_class=np.asarray(tcls, np.uint8),
                                       tri_building=np.full(len(T), -1, np.int32), tri_surface="mesh", lod=lod))


def read_mesh_file(path, lod_hint: int | None = None) -> RawModel:
    path = Path(path)
    ext = path.suffix.lower()
    raw = RawModel(path=str(path), fmt=ext.lstrip(".").upper())
    lod = _lod_from_name(path, lod_hint)
    if ext == ".obj":
        _read_obj(path, raw, lod)
    elif ext == ".ply":
        _read_ply(path, raw, lod)
    else:
        raise InputError(path, "unknown mesh format (expected .obj or .ply)")
    return raw
