"""Benchmark: virtual-camera speed on the Route 3 LoD2 model, and loading the TUM campus CityGML.

    .venv/bin/python bench/render.py [--shared ../shared] [--repeats 7] [--json]

Renders from Route 3's first GNSS/INS pose (adapter camera and mount) at 2464x2056 and 616x514 and prints
rays per second for VirtualCamera.render next to open3d's bare cast_rays on the same rays (the ceiling),
their ratio, and the time of a render whose derived images (depth, xyz, building, class) are all read.
Then loads TUM_Munich.gml (Gauss-Krüger zone 4 -> EPSG:25832) in a fresh process and
prints the load time and the process's peak resident memory above a bare `import fusionloc.citymodel`.
Wall-clock medians on this machine: inflated when the cores are shared.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

_LOAD_CHILD = """
import sys, time
from fusionloc.citymodel import load_city_model

def hwm_kb():  # peak resident memory of this process (VmHWM is fresh after exec, unlike ru_maxrss)
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1])
    return 0

base = hwm_kb()
t = time.perf_counter()
m = load_city_model(sys.argv[1], project_crs="EPSG:25832")
dt = time.perf_counter() - t
print(dt, base, hwm_kb(), m.n_triangles, len(m.building_ids))
"""


def _times(fn, repeats: int) -> tuple[float, float]:
    """(best, median) wall-clock seconds; the best is the figure least inflated by other load."""
    fn()  # warm-up: builds the ray cache and open3d's threads
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.min(ts)), float(np.median(ts))


def _read_all(r) -> None:
    """Read every derived per-pixel image of a Render (they are computed on first read)."""
    for name in ("depth", "xyz", "building", "surface_class"):
        getattr(r, name)


def bench_render(route3: Path, repeats: int) -> dict:
    import open3d as o3d

    from fusionloc.citymodel import load_city_model
    from fusionloc.datasets.route3 import CRS, T_body_cam, camera_model, read_route3, track_poses
    from fusionloc.render import VirtualCamera

    src = read_route3(route3)
    origin = np.floor(src["enh"][0])
    t = time.perf_counter()
    mesh = load_city_model(src["mesh"], lod=2, source_crs=CRS, project_crs=CRS, origin=origin)
    load_s = time.perf_counter() - t
    vc = VirtualCamera(mesh)
    T = track_poses(src["enh"] - origin)[0] @ T_body_cam()
    out = {"route3_obj": {"triangles": mesh.n_triangles, "load_s": load_s}, "render": []}
    for scale in (1.0, 0.25):
        cam = camera_model().scaled(scale)
        n = cam.width * cam.height
        rays = np.empty((n, 6), np.float32)
        rays[:, :3] = T[:3, 3]
        rays[:, 3:] = vc.camera_rays(cam) @ T[:3, :3].T.astype(np.float32)
        tensor = o3d.core.Tensor.from_numpy(rays)
        # interleaved, so that both see the same load
        best, med, best_raw, med_raw, best_all = [], [], [], [], []
        for _ in range(3):
            b, m = _times(lambda cam=cam: vc.render(cam, T), max(repeats // 3, 1))
            br, mr = _times(lambda tensor=tensor: vc.scene.cast_rays(tensor), max(repeats // 3, 1))
            ba, _ = _times(lambda cam=cam: _read_all(vc.render(cam, T)), max(repeats // 3, 1))
            best.append(b), med.append(m), best_raw.append(br), med_raw.append(mr), best_all.append(ba)
        dt, dt_med, dt_raw, dt_raw_med = min(best), float(np.median(med)), min(best_raw), float(np.median(med_raw))
        hit = float(vc.render(cam, T).hit.mean())
        out["render"].append({"width": cam.width, "height": cam.height, "render_s": dt, "render_median_s": dt_med,
                              "rays_per_s": n / dt, "rays_per_s_median": n / dt_med, "open3d_cast_s": dt_raw,
                              "open3d_rays_per_s": n / dt_raw, "open3d_rays_per_s_median": n / dt_raw_med,
                              "hit_fraction": hit, "render_all_fields_s": min(best_all),
                              "render_ratio_to_open3d": dt_raw / dt})
    return out


def bench_load(gml: Path) -> dict:
    """Load in a fresh process so that the peak memory is the loader's own."""
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-c", _LOAD_CHILD, str(gml)], capture_output=True, text=True, env=env,
                       cwd=ROOT, check=True)
    dt, base, peak, n, b = (float(x) for x in r.stdout.split())
    return {"file": str(gml), "size_mb": gml.stat().st_size / 2**20, "load_s": dt, "triangles": int(n),
            "buildings": int(b), "peak_rss_mb": peak / 1024.0, "peak_rss_above_import_mb": (peak - base) / 1024.0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shared", type=Path, default=Path(os.environ.get("FUSIONLOC_SHARED", ROOT.parent / "shared")))
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = ap.parse_args()
    data = args.shared / "data"
    res = bench_render(data / "route3-munich", args.repeats)
    res["tum_munich_gml"] = bench_load(data / "citymodels" / "tum-campus-lod2-gk4" / "TUM_Munich.gml")
    res["cpus"] = os.cpu_count()
    if args.json:
        print(json.dumps(res, indent=2))
        return
    r3 = res["route3_obj"]
    print(f"Route 3 TUM_LoD2.obj: {r3['triangles']} triangles, loaded in {r3['load_s']:.2f} s; {res['cpus']} CPUs")
    print("M rays/s, best (median) of the repeats; open3d = bare cast_rays on the same rays")
    print(f"{'resolution':>12} {'render ms':>10} {'render M rays/s':>16} {'open3d M rays/s':>16} {'ratio':>6} "
          f"{'all fields ms':>14} {'hit':>5}")
    for r in res["render"]:
        print(f"{r['width']:>5}x{r['height']:<6} {1000 * r['render_s']:10.1f} "
              f"{r['rays_per_s'] / 1e6:7.2f} ({r['rays_per_s_median'] / 1e6:5.2f}) "
              f"{r['open3d_rays_per_s'] / 1e6:7.2f} ({r['open3d_rays_per_s_median'] / 1e6:5.2f}) "
              f"{r['render_ratio_to_open3d']:6.2f} {1000 * r['render_all_fields_s']:14.1f} {r['hit_fraction']:5.2f}")
    g = res["tum_munich_gml"]
    print(f"TUM_Munich.gml ({g['size_mb']:.1f} MB, {g['buildings']} buildings, {g['triangles']} triangles): "
          f"loaded in {g['load_s']:.2f} s, peak RSS {g['peak_rss_mb']:.0f} MB "
          f"({g['peak_rss_above_import_mb']:.0f} MB above the bare import)")


if __name__ == "__main__":
    main()
