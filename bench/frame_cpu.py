"""Process CPU and wall per frame of a run's frame loop, segmentation included, by stage.

    .venv/bin/python bench/nomask.py route3 --seeds 0 --only nomask --out OUT          # writes the run's toml
    .venv/bin/python bench/frame_cpu.py OUT/route3_nomask_s0.toml --out poses.json
    PYTHONPATH=/path/to/other/tree .venv/bin/python bench/frame_cpu.py ...             # the same on another tree
    .venv/bin/python bench/frame_cpu.py OUT/route3_nomask_s0.toml --scale 0.5       # Route 3 at 1232x1028

The frame loop runs as ``fusionloc run`` runs it (the causal prior, the computed masks, model_edges), without
the fusion and the report.  Per frame: process CPU (every thread of the process, so the two cores' ray casts
count twice) and wall from one frame's end to the next (the first frame, which loads the segmentation and
the ray-casting scene, is left out of the medians), the frame record's ``seconds.total`` (the frontend alone),
and CPU in the segmentation (``segment_image``, its own thread's: with ``run.prefetch_frames`` it runs for the
next frame beside this one) and in its model-guided refinement (``refine_with_model``, process CPU, GrabCut
and the render at the prior included).  --out: every frame's poses and stage seconds as JSON, for
bench/compare_frames.py-style checks.  --scale: the camera scaled and each image resized to it as it is read
(in the prefetch thread), e.g. Route 3's 2464x2056 photos at 1232x1028.  The 1-minute load average is printed
before and after.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import time
from pathlib import Path

import numpy as np


def _timed(module, name: str, acc: dict, clock=time.process_time) -> None:
    """Wrap module.name so that its CPU by ``clock`` adds to acc[name] (the callers look it up at each call)."""
    fn = getattr(module, name)

    @functools.wraps(fn)
    def wrapper(*a, **k):
        t0 = clock()
        try:
            return fn(*a, **k)
        finally:
            acc[name] = acc.get(name, 0.0) + clock() - t0

    setattr(module, name, wrapper)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("config", type=Path)
    ap.add_argument("--lod", type=int, default=2)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--scale", type=float, default=1.0, help="the camera (and the images) at this scale")
    a = ap.parse_args()

    import fusionloc.segmentation.refine as refine
    import fusionloc.segmentation.street as street
    from fusionloc.config import load_config
    from fusionloc.frame_loop import localize_frames
    from fusionloc.pipeline import _reference_at, load_run_mesh, prepare_inputs
    from fusionloc.prior import make_prior
    from fusionloc.render import VirtualCamera

    cfg = load_config(a.config)
    inputs = prepare_inputs(cfg, progress=False)
    drive, times = inputs.drive, inputs.times
    T_true_cam = _reference_at(drive, times) @ drive.T_body_cam
    vc = VirtualCamera(load_run_mesh(drive, a.lod, cfg))
    stage: dict[str, float] = {}
    # the network runs on one thread, the next frame's in the prefetch thread: that thread's CPU alone
    _timed(street, "segment_image", stage, time.thread_time)
    _timed(refine, "refine_with_model", stage)
    rows: list[dict] = []
    load0 = os.getloadavg()[0]
    last = [time.process_time(), time.perf_counter()]

    def on_frame(frame, record, prior, image):
        c, w = time.process_time(), time.perf_counter()
        info = record.match_info or {}
        rows.append({"cpu": c - last[0], "wall": w - last[1], "total": record.seconds.get("total"),
                     "stages": dict(stage), "match": info.get("seconds", {}), "ok": record.ok,
                     "T_world_cam": None if record.T_world_cam is None else np.asarray(record.T_world_cam).tolist(),
                     "T_candidate": info.get("T_candidate"), "T_region": info.get("T_region")})
        stage.clear()
        last[:] = [time.process_time(), time.perf_counter()]

    priors = make_prior(inputs.gnss, drive.T_body_cam, drive.lever_arm, cfg, a.lod, times)
    camera = drive.camera if a.scale == 1.0 else drive.camera.scaled(a.scale)
    localize_frames(inputs.frames, priors, vc, camera, cfg, lod=a.lod, T_true_cam=T_true_cam, on_frame=on_frame)
    load1 = os.getloadavg()[0]
    rest = rows[1:] or rows

    def med(f):
        return float(np.median([f(r) for r in rest]))

    print(f"{len(rows)} frames ({a.config}, {camera.width}x{camera.height}), load average {load0:.1f} -> "
          f"{load1:.1f}; medians over frames 1..:")
    print(f"  process CPU {med(lambda r: r['cpu']):.3f} s/frame, wall {med(lambda r: r['wall']):.3f} s/frame, "
          f"seconds.total {med(lambda r: r['total'] or 0.0):.3f} s")
    print(f"  CPU in segment_image {med(lambda r: r['stages'].get('segment_image', 0.0)):.3f} s, "
          f"refine_with_model {med(lambda r: r['stages'].get('refine_with_model', 0.0)):.3f} s")
    keys = sorted({k for r in rest for k in r["match"]})
    print("  matcher wall: " + ", ".join(f"{k} {med(lambda r, k=k: r['match'].get(k, 0.0)):.3f}" for k in keys))
    if a.out is not None:
        a.out.write_text(json.dumps(rows))


if __name__ == "__main__":
    main()
