"""The region search from the truth masks, the shipped segmentation and its model-guided refinement, frame by
frame on canyon drives: where a segmentation leads the search astray (docs/model_edges.md).

    .venv/bin/python bench/region_masks.py --drives logs/bench/seeds/s3 logs/bench/seeds/s5 --frames 8

For each frame the prior is the true camera pose moved by --offset-m in a random direction and turned by
--offset-deg (seeded as bench/frontend.py does), the shipped segmentation is refined from the render at that
prior (band from the same offsets, as a run without a predictor's covariance does), and
``region_align`` runs from the prior on each mask set.  Printed per LoD and mask set: the median position
error of the search's pose (total and in the true camera frame: right, down, forward), the share under 2 m,
and the median region cost at the search's pose and at the true pose (a cost lower at the truth than at the
search's pose would be a search failure; higher, a cost whose minimum the masks moved).  The sets "shipped sky"
and "refined sky" score the computed masks by the skyline alone (``region_align(cost="sky")``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
#: mask set and cost: the truth masks, the shipped segmentation and its refinement by building and sky
#: ("regions"), and the computed ones by the skyline alone ("sky")
MASK_SETS = ("truth", "shipped", "refined", "truth sky", "shipped sky", "refined sky", "truth horizon",
             "shipped horizon", "refined horizon")


def run(drives: list[Path], lods: list[int], n_frames: int, off_m: float, off_deg: float, seed: int,
        wanted: tuple[str, ...] = MASK_SETS) -> dict:
    from fusionloc.citymodel import load_city_model
    from fusionloc.datasets.drive import load_drive
    from fusionloc.frame_loop import frame_inputs
    from fusionloc.geometry import interpolate_poses, perturb_pose
    from fusionloc.matching.model_edges import ModelEdgesConfig
    from fusionloc.matching.region_align import region_align
    from fusionloc.render import VirtualCamera, cull_near
    from fusionloc.segmentation.refine import band_from_prior, refine_with_model, render_prior
    from fusionloc.segmentation.street import segment_image

    cfg = ModelEdgesConfig()
    kw = dict(sigma_m=cfg.region_sigma_m, sigma_deg=cfg.region_sigma_deg, width=cfg.region_width,
              samples=cfg.region_samples, iterations=cfg.region_iterations, elites=cfg.region_elites,
              smoothing=cfg.region_smoothing, occluder_weight=cfg.region_occluder_weight,
              nonbuilding_weight=cfg.region_nonbuilding_weight)
    out: dict = {}
    for d in drives:
        drive = load_drive(d)
        frames = drive.frames[:n_frames]
        ref = drive.reference
        T_cam = interpolate_poses(ref.t, ref.poses, np.array([f.t for f in frames])) @ drive.T_body_cam
        cam = drive.camera
        for lod in lods:
            mesh = load_city_model(drive.model_path(lod), lod=lod, origin=drive.origin)
            vc = VirtualCamera(cull_near(mesh, T_cam[:, :3, 3], 200.0))
            rng = np.random.default_rng(seed)
            priors = [perturb_pose(T, rng, off_m, off_deg) for T in T_cam]
            for i, frame in enumerate(frames):
                image, building, sky = frame_inputs(frame, cam)
                if building is None:
                    continue
                seg = segment_image(image)
                render = render_prior(vc, cam, priors[i])
                refined = refine_with_model(image, seg, render, band_from_prior(render, off_m, np.deg2rad(off_deg)))
                sets = {"truth": (building, sky, "regions"), "shipped": (seg.building, seg.sky, "regions"),
                        "refined": (refined.building, refined.sky, "regions"),
                        "truth sky": (building, sky, "sky"), "shipped sky": (seg.building, seg.sky, "sky"),
                        "refined sky": (refined.building, refined.sky, "sky"),
                        "truth horizon": (building, sky, "horizon"),
                        "shipped horizon": (seg.building, seg.sky, "horizon"),
                        "refined horizon": (refined.building, refined.sky, "horizon")}
                for name, (b, s, cost) in sets.items():
                    if name not in wanted:
                        continue
                    ra = region_align(vc, cam, b, s, priors[i], cost=cost, **kw)
                    at_truth = region_align(vc, cam, b, s, T_cam[i], cost=cost,
                                            **dict(kw, sigma_m=1e-4, sigma_deg=1e-4, iterations=1),
                                            polish_rounds=0)
                    e = (ra.T_world_cam[:3, 3] - T_cam[i][:3, 3]) @ T_cam[i][:3, :3]
                    out.setdefault((lod, name), []).append(np.r_[np.linalg.norm(e), np.abs(e), ra.cost,
                                                                 at_truth.cost])
    return out


def table(res: dict) -> str:
    lines = ["| LoD | masks | frames | error median m | right / down / forward m | under 2 m | cost found / at truth |",
             "| --- | --- | ---: | ---: | --- | ---: | --- |"]
    for (lod, name), rows in sorted(res.items(), key=lambda kv: (-kv[0][0], kv[0][1])):
        v = np.array(rows)
        m = np.median(v, axis=0)
        lines.append(f"| {lod} | {name} | {len(v)} | {m[0]:.2f} | {m[1]:.2f} / {m[2]:.2f} / {m[3]:.2f} | "
                     f"{np.mean(v[:, 0] < 2.0):.0%} | {m[4]:.0f} / {m[5]:.0f} |")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--drives", type=Path, nargs="+", required=True, help="canyon drives with their masks")
    ap.add_argument("--lods", type=int, nargs="+", default=[3, 2])
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--offset-m", type=float, default=5.0)
    ap.add_argument("--offset-deg", type=float, default=5.0)
    ap.add_argument("--seed", type=int, default=3, help="the priors' seed (bench/frontend.py's default)")
    ap.add_argument("--sets", nargs="+", default=list(MASK_SETS), choices=MASK_SETS, help="mask sets and costs")
    a = ap.parse_args(argv)
    print(table(run(a.drives, a.lods, a.frames, a.offset_m, a.offset_deg, a.seed, tuple(a.sets))))


if __name__ == "__main__":
    main()
