"""Benchmark of the drive simulator: seconds per stage for a drive (default: the two cases of issue #3).

    .venv/bin/python bench/simulate.py                      # 60 x 616x514 and 200 x 1232x1028, canyon
    .venv/bin/python bench/simulate.py --frames 200 --width 1232 --height 1028 --workers 2

Targets on 2 unloaded cores: 60 frames at 616x514 well under 30 s; 200 frames at 1232x1028 under 60 s.
Prints wall and CPU seconds (CPU, of this process and its rendering processes, is the figure to compare when
other jobs share the cores) and the per-frame stages of the rendering processes, wall/CPU ms: cast = ray
buffer + primary rays, shadow = the frame's triangle tables + sun occlusion rays, shade = textures, patterns,
light, sky, exposure clip and gamma, compose = blur + sensor noise, mask = classes to the Cityscapes palette,
encode = writing the image and the mask.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path


def _cpu_s() -> float:
    """CPU seconds of this process and of its finished children (the frame-rendering processes)."""
    import resource

    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def run(frames: int, width: int, height: int, preset: str, seed: int, workers: int, keep: Path | None,
        image_format: str = "png") -> dict:
    from fusionloc.datasets import synthetic

    out = keep or Path(tempfile.mkdtemp(prefix="fusionloc-bench-sim-"))
    t0, c0 = time.perf_counter(), _cpu_s()
    synthetic.simulate_drive(out, preset=preset, frames=frames, seed=seed, width=width, height=height,
                             workers=workers, image_format=image_format)
    total, cpu = time.perf_counter() - t0, _cpu_s() - c0
    timing = dict(synthetic.LAST_TIMING)
    stages = timing.pop("stages")
    n = stages.pop("frames", (frames, frames))[0]
    res = {"frames": frames, "width": width, "height": height, "preset": preset, "image_format": image_format,
           "total_s": round(total, 2), "cpu_s": round(cpu, 2),
           **{k: round(v, 2) if isinstance(v, float) else v for k, v in timing.items()},
           # per frame, in the rendering process: wall and CPU milliseconds of each stage
           "per_frame_ms": {k: [round(1000 * w / n, 1), round(1000 * c / n, 1)] for k, (w, c) in stages.items()},
           "bytes": sum(p.stat().st_size for p in out.rglob("*") if p.is_file())}
    if keep is None:
        shutil.rmtree(out, ignore_errors=True)
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, nargs="*", default=None)
    ap.add_argument("--width", type=int, default=None)
    ap.add_argument("--height", type=int, default=None)
    ap.add_argument("--preset", default="canyon")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=0, help="frame-rendering processes (0 = auto)")
    ap.add_argument("--image-format", default="png", choices=["png", "jpg"])
    ap.add_argument("--keep", type=Path, default=None, help="write the drive here and keep it")
    ap.add_argument("--json", type=Path, default=None, help="also write the results as JSON")
    a = ap.parse_args()
    if a.frames is None:
        cases = [(60, 616, 514), (200, 1232, 1028)]
    else:
        cases = [(f, a.width or 616, a.height or 514) for f in a.frames]
    results = []
    for f, w, h in cases:
        r = run(f, w, h, a.preset, a.seed, a.workers, a.keep, a.image_format)
        results.append(r)
        stages = ", ".join(f"{k} {w:.0f}/{c:.0f}" for k, (w, c) in r["per_frame_ms"].items())
        print(f"{f:4d} frames {w}x{h} ({a.preset}, {a.image_format}, workers {r['workers']}): "
              f"total {r['total_s']:.1f} s "
              f"wall, {r['cpu_s']:.1f} s CPU; world {r['world_s']:.1f} s, then frames {r['images_s']:.1f} s (models "
              f"{r['models_s']:.1f} s and gnss {r['gnss_s']:.1f} s meanwhile); {r['bytes'] / 1e6:.0f} MB\n"
              f"     per frame, ms wall/CPU: {stages}", flush=True)
    if a.json:
        a.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
