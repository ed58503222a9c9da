"""Benchmark: a city-wide tiled model (the simulator's grid city), loaded along a drive only.

    .venv/bin/python bench/tiles.py [--out DIR] [--extent 10000] [--tile 1000] [--json FILE]

--out defaults to fusionloc-city in the system's temporary folder.

Writes (once, kept in --out) a grid city of --extent x --extent metres as --tile tiles, CityGML and gzipped
CityJSON, and indexes both (`fusionloc model index`).  Then, each in a fresh process:
  - corridor: the tiles within 250 m (the run's cull radius) of a 1 / 2.5 / 5 / 10 km drive along the streets,
    loaded at once as `fusionloc run` does (citymodel.tiles.load_tiles_near): load_s, load_cpu_s, load_peak_mb;
  - window: the same drives walked in 10 m steps with citymodel.tiles.TileWindow (tiles loaded ahead, dropped
    behind): peak memory and the most tiles held at once;
  - render: one 616x514 virtual-camera frame on the 5 km corridor's mesh against one in the demo's canyon.
Peak memory is the process's VmHWM; wall-clock figures are inflated when the machine's cores are shared, the
process's CPU seconds (cpu_s) much less so.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RADIUS_M = 250.0

_CHILD = r"""
import json, sys, time
import numpy as np

def hwm_mb():
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return 0.0

from fusionloc.citymodel.tiles import TileWindow, load_tiles_near, read_index
from fusionloc.datasets.synthetic.tiles import grid_street_track

mode, folder, length, radius = sys.argv[1], sys.argv[2], float(sys.argv[3]), float(sys.argv[4])
index, _ = read_index(folder)
origin = np.array(json.loads(sys.argv[5]))
track = grid_street_track(length)
base = hwm_mb()
t, cpu = time.perf_counter(), time.process_time()
out = {"mode": mode, "length_m": length, "tiles_total": len(index["tiles"])}
if mode == "corridor":
    mesh, files = load_tiles_near(folder, track, radius, lod=2, project_crs=index["crs"], origin=origin)
    out.update(tiles=len(files), buildings=int(len(np.unique(mesh.tri_building))), triangles=mesh.n_triangles,
               load_s=time.perf_counter() - t, load_cpu_s=time.process_time() - cpu, load_peak_mb=hwm_mb())
    if len(sys.argv) > 6:
        from fusionloc.datasets.synthetic import default_camera
        from fusionloc.datasets.synthetic.city import generate_city
        from fusionloc.datasets.synthetic.facades import lod2
        from fusionloc.datasets.synthetic.geom import buildings_to_mesh
        from fusionloc.render import VirtualCamera

        cam = default_camera(616, 514)
        def pose(p, q):  # camera at p looking at q, x right, y down, z forward
            z = (q - p) / np.linalg.norm(q - p)
            x = np.cross(z, [0, 0, 1.0]); x /= np.linalg.norm(x)
            T = np.eye(4); T[:3, :3] = np.column_stack([x, np.cross(z, x), z]); T[:3, 3] = p
            return T
        def per_frame(vc, T, n=7):
            vc.render(cam, T)
            ts = []
            for _ in range(n):
                t0 = time.perf_counter(); vc.render(cam, T); ts.append(time.perf_counter() - t0)
            return float(np.median(ts))
        k = len(track) // 2
        city_s = per_frame(VirtualCamera(mesh), pose(track[k], track[k + 20]))
        spec = generate_city(seed=0, preset="canyon", length=300.0)
        canyon = buildings_to_mesh(lod2(spec))
        r = spec.route
        p0 = np.array([*r.xy[len(r.xy) // 2], 1.5]); p1 = np.array([*r.xy[len(r.xy) // 2 + 20], 1.5])
        canyon_s = per_frame(VirtualCamera(canyon), pose(p0, p1))
        out.update(render_city_ms=1000 * city_s, render_canyon_ms=1000 * canyon_s,
                   render_city_triangles=mesh.n_triangles, render_canyon_triangles=canyon.n_triangles)
else:
    w = TileWindow(folder, radius, lod=2, project_crs=index["crs"], origin=origin)
    most = 0
    for p in track[::10]:
        w.update(p)
        most = max(most, len(w.loaded))
        w.mesh
    out.update(tiles_held_max=most)
out.update(seconds=time.perf_counter() - t, cpu_s=time.process_time() - cpu, peak_mb=hwm_mb(), base_mb=base)
print(json.dumps(out))
"""


def _child(*args) -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-c", _CHILD, *map(str, args)], capture_output=True, text=True, env=env)
    if r.returncode:
        raise SystemExit(r.stderr)
    return json.loads(r.stdout.strip().splitlines()[-1])


def write_city(out: Path, extent: float, tile: float) -> dict:
    """The grid city as CityGML and gzipped CityJSON tiles, indexed; reused when already there."""
    from fusionloc.citymodel.tiles import INDEX_NAME, index_tiles
    from fusionloc.datasets.synthetic.tiles import grid_city, write_tiles

    origin = [691000.0, 5330000.0, 520.0]
    timings = {}
    if not all((out / k / INDEX_NAME).is_file() for k in ("citygml", "cityjson")):
        t = time.perf_counter()
        buildings = grid_city(extent)
        timings["generate_s"] = time.perf_counter() - t
        for kind in ("citygml", "cityjson"):
            t = time.perf_counter()
            (out / kind).mkdir(parents=True, exist_ok=True)
            write_tiles(out / kind, buildings, crs="EPSG:25832", origin=origin, tile_size_m=tile,
                        fmt=kind, compress=kind == "cityjson")
            timings[f"write_{kind}_s"] = time.perf_counter() - t
            t = time.perf_counter()
            index_tiles(out / kind)
            timings[f"index_{kind}_s"] = time.perf_counter() - t
    info = {}
    for kind in ("citygml", "cityjson"):
        idx = json.loads((out / kind / INDEX_NAME).read_text())
        info[kind] = {"tiles": len(idx["tiles"]), "buildings": idx["buildings"]}
    return {"origin": origin, "timings": timings, **info}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path(tempfile.gettempdir()) / "fusionloc-city")
    ap.add_argument("--extent", type=float, default=10000.0)
    ap.add_argument("--tile", type=float, default=1000.0)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    sys.path.insert(0, str(ROOT))
    city = write_city(a.out, a.extent, a.tile)
    print(f"city: {city}")
    rows = []
    for kind in ("citygml", "cityjson"):
        for length in (1000.0, 2500.0, 5000.0, 10000.0):
            for mode in ("corridor", "window"):
                extra = ["render"] if (mode, length, kind) == ("corridor", 5000.0, "citygml") else []
                r = _child(mode, a.out / kind, length, RADIUS_M, json.dumps(city["origin"]), *extra)
                r["format"] = kind
                rows.append(r)
                print(json.dumps(r))
    if a.json:
        a.json.write_text(json.dumps({"city": city, "runs": rows}, indent=1))


if __name__ == "__main__":
    main()
