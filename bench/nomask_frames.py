"""Per frame of a run without masks: where the prior and the matcher's pose (refused or not) lie against the
reference, and the computed masks with the model's outline over the photo.

    .venv/bin/python bench/nomask.py route3 --seeds 0 --out logs/bench/nomask          # writes the run's toml
    .venv/bin/python bench/nomask_frames.py logs/bench/nomask/route3_nomask_s0.toml --png 0,4,9 \
        --out logs/bench/nomask_frames/s0

The frame loop runs as ``fusionloc run`` runs it (the causal prior, the computed masks, model_edges); for each
frame the table gives the prior's horizontal error with its along / cross-track split and its stated 1-sigma
horizontal position error (the largest axis), the region search's pose and the matcher's final pose (the one
the gates judge, ``match_info.T_candidate``) the same way, the jump from the prior, and the frame's outcome.
PNGs (--png): the photo with the computed masks tinted (sky blue, building red), the model's outline at the
prior (orange), at the reference (white) and at the matcher's pose (cyan); the masks are those refined at the
prior (``frame_masks``).  --truth-drive scores them against a drive's mask files (IoU per frame in
frames.json, medians printed); --cfg and --band change the settings of this run only.  --masks-only skips the
matcher: each frame's masks at its prior (the prior learning from no fix), scored against --truth-drive beside
the network's alone (masks.json); --refine-options JSON: keyword arguments of refine_with_model for this run
(e.g. '{"max_band_share": 0.5}': no refinement where the band covers more than half the image, as
matching.refine_max_band_share; '{"vegetation_on_wall": true}' as matching.refine_vegetation_on_wall).
docs/route3_nomask.md.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

import numpy as np

CANDIDATE_COLOUR = (0, 255, 255)


def _split(poses: list[np.ndarray | None], times: np.ndarray, ref) -> list[tuple[float, float, float]]:
    """(horizontal, along, cross, up) error of each pose (NaN where None) against the reference camera poses."""
    from fusionloc.evaluation.metrics import per_frame_errors
    from fusionloc.types import Trajectory

    P = np.array([np.full((4, 4), np.nan) if p is None else np.asarray(p, float) for p in poses])
    e = per_frame_errors(Trajectory(times, P), ref)
    return list(zip(e["h"], e["along"], e["cross"], e["dz"]))


def _sigma_rot_deg(prior) -> float:
    if prior.cov is None:
        return float("nan")
    return float(np.degrees(np.sqrt(max(np.linalg.eigvalsh(np.asarray(prior.cov, float)[:3, :3]).max(), 0.0))))


def _sigma_h(prior) -> float:
    from fusionloc.geometry import position_cov_world

    if prior.cov is None or prior.T_world_body is None:
        return float("nan")
    c = position_cov_world(prior.T_world_body, np.asarray(prior.cov, float))[:2, :2]
    return float(np.sqrt(max(np.linalg.eigvalsh(c).max(), 0.0)))


def _ious(mask_path: Path, building, sky) -> tuple[float, float]:
    """(building IoU, sky IoU) of computed masks against a drive's mask file (resized to them)."""
    import cv2

    from fusionloc.frame_loop import read_mask, read_sky

    out = []
    for truth, got in ((read_mask(mask_path), building), (read_sky(mask_path), sky)):
        if truth is None or got is None:
            out.append(float("nan"))
            continue
        t = cv2.resize(truth.astype(np.uint8), got.shape[::-1], interpolation=cv2.INTER_NEAREST) > 0
        out.append(float((t & got).sum() / max((t | got).sum(), 1)))
    return out[0], out[1]


def _png(path: Path, image, mask, sky, vc, camera, T_prior, T_ref, T_cand) -> None:
    import cv2

    from fusionloc.segmentation import BUILDING, OTHER, SKY
    from fusionloc.viz.overlays import draw_overlay, model_silhouette

    labels = np.full(image.shape[:2], OTHER, np.uint8)
    if mask is not None:
        labels[mask] = BUILDING
    if sky is not None:
        labels[sky] = SKY
    out = draw_overlay(image, labels, model_silhouette(vc, camera, T_prior), model_silhouette(vc, camera, T_ref))
    polys = [np.rint(s - 0.5).astype(np.int32).reshape(-1, 1, 2) for s in model_silhouette(vc, camera, T_cand)]
    cv2.polylines(out, polys, False, (0, 0, 0), 4, cv2.LINE_8)
    cv2.polylines(out, polys, False, CANDIDATE_COLOUR, 2, cv2.LINE_8)
    cv2.imwrite(str(path), cv2.cvtColor(out, cv2.COLOR_RGB2BGR))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("config", type=Path)
    ap.add_argument("--lod", type=int, default=2)
    ap.add_argument("--png", default="", help="frame indices to draw, comma separated")
    ap.add_argument("--out", type=Path, default=Path("logs/bench/nomask_frames"))
    ap.add_argument("--cfg", default="", help="JSON of [matching.model_edges] overrides")
    ap.add_argument("--band", choices=("largest_axis", "per_axis"), default=None,
                    help="[matching] refine_band for the run (default: the config's)")
    ap.add_argument("--truth-drive", type=Path, default=None, help="the drive folder with the masks (its "
                    "frames.csv in the same order): each frame's computed masks are scored against them")
    ap.add_argument("--masks-only", action="store_true", help="no matcher: score the masks at each prior, the "
                    "network's alone beside them (needs --truth-drive)")
    ap.add_argument("--refine-options", type=json.loads, default={}, help="JSON of refine_with_model's keywords")
    a = ap.parse_args()
    # the band gate is a setting of the run (frame_masks passes it to refine_with_model)
    band_share = a.refine_options.pop("max_band_share", None)
    on_wall = a.refine_options.pop("vegetation_on_wall", None)  # as matching.refine_vegetation_on_wall
    open_sky = a.refine_options.pop("open_sky_above_share", None)  # as matching.refine_open_sky_band_share
    if a.refine_options:  # frame_masks looks refine_with_model up in its module on each call
        import functools

        import fusionloc.segmentation.refine as refine

        refine.refine_with_model = functools.partial(refine.refine_with_model, **a.refine_options)

    import fusionloc.frame_loop as loop
    from fusionloc.config import load_config
    from fusionloc.frame_loop import localize_frames
    from fusionloc.geometry import pose_error
    from fusionloc.pipeline import _reference_at, load_run_mesh, prepare_inputs
    from fusionloc.prior import make_prior
    from fusionloc.render import VirtualCamera
    from fusionloc.segmentation.frames import frame_masks
    from fusionloc.types import Trajectory

    matching: dict = {"model_edges": json.loads(a.cfg)} if a.cfg else {}
    if band_share is not None:
        matching["refine_max_band_share"] = band_share
    if on_wall is not None:
        matching["refine_vegetation_on_wall"] = bool(on_wall)
    if open_sky is not None:
        matching["refine_open_sky_band_share"] = float(open_sky)
    if a.band:
        matching["refine_band"] = a.band
    overrides = {"matching": matching} if matching else None
    cfg = load_config(a.config, overrides)
    inputs = prepare_inputs(cfg, progress=False)
    drive = inputs.drive
    times = inputs.times
    T_true_cam = _reference_at(drive, times) @ drive.T_body_cam
    ref = Trajectory(times, T_true_cam)
    vc = VirtualCamera(load_run_mesh(drive, a.lod, cfg))
    want = {int(s) for s in a.png.split(",") if s}
    a.out.mkdir(parents=True, exist_ok=True)
    priors_seen: list = []

    truth_masks = []
    if a.truth_drive is not None:
        import csv

        truth_masks = [a.truth_drive / r["mask"] if r.get("mask") else None
                       for r in csv.DictReader(open(a.truth_drive / "frames.csv"))]
    ious: dict[int, tuple[float, float]] = {}

    def on_frame(frame, record, prior, image):
        priors_seen.append(prior)
        k = len(priors_seen) - 1
        if (k in want or truth_masks) and image is not None:
            mask, sky = frame_masks(image, None, None, prior.matching, Counter(),
                                    prior_view=loop.prior_view(vc, drive.camera, prior, cfg))
            if truth_masks and truth_masks[k] is not None:
                ious[k] = _ious(truth_masks[k], mask, sky)
        if k in want and image is not None:
            cand = (record.match_info or {}).get("T_candidate")
            _png(a.out / f"frame{k:02d}.png", image, mask, sky, vc, drive.camera, prior.T_world_cam,
                 T_true_cam[k], None if cand is None else np.array(cand))

    priors = make_prior(inputs.gnss, drive.T_body_cam, drive.lever_arm, cfg, a.lod, times)
    if a.masks_only:
        _masks_only(a, inputs.frames, priors, vc, drive.camera, cfg, T_true_cam, truth_masks, want)
        return
    recs = localize_frames(inputs.frames, priors, vc, drive.camera, cfg, lod=a.lod, T_true_cam=T_true_cam,
                           on_frame=on_frame)[cfg.run.method]
    infos = [r.match_info or {} for r in recs]
    e_prior = _split([p.T_world_cam for p in priors_seen], times, ref)
    e_region = _split([np.array(i["T_region"]) if "T_region" in i else None for i in infos], times, ref)
    e_cand = _split([np.array(i["T_candidate"]) if "T_candidate" in i else None for i in infos], times, ref)
    rows = ["| frame | prior h (along / cross / up) m | prior rot err deg | prior sigma_h m / sigma_rot deg | "
            "region pose h (along / cross / up) m | "
            "matcher pose h (along / cross / up) m | rot err deg | jump m / deg | outcome |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]

    def f(e):
        return "—" if not np.isfinite(e[0]) else f"{e[0]:.2f} ({e[1]:+.2f} / {e[2]:+.2f} / {e[3]:+.2f})"

    out = []
    for k, r in enumerate(recs):
        i = infos[k]
        rot = "—"
        if "T_candidate" in i:
            rot = f"{np.degrees(pose_error(np.array(i['T_candidate']), T_true_cam[k])[1]):.1f}"
        jump = f"{i['jump_m']:.2f} / {i['jump_deg']:.1f}" if "jump_m" in i else "—"
        outcome = "fix" if r.ok else r.reason
        prior_rot = np.degrees(pose_error(priors_seen[k].T_world_cam, T_true_cam[k])[1])
        rows.append(f"| {k} | {f(e_prior[k])} | {prior_rot:.1f} | {_sigma_h(priors_seen[k]):.2f} / "
                    f"{_sigma_rot_deg(priors_seen[k]):.1f} | {f(e_region[k])} | "
                    f"{f(e_cand[k])} | {rot} | {jump} | {outcome} |")
        out.append({"frame": k, "prior": e_prior[k], "sigma_h": _sigma_h(priors_seen[k]),
                    "sigma_rot_deg": _sigma_rot_deg(priors_seen[k]), "prior_rot_deg": prior_rot,
                    "prior_sigma_rot_body_deg": None if priors_seen[k].cov is None else
                    np.degrees(np.sqrt(np.clip(np.diag(np.asarray(priors_seen[k].cov, float))[:3], 0, None))).tolist(),
                    "region": e_region[k],
                    "candidate": e_cand[k], "iou_building_sky": ious.get(k), "ok": r.ok, "reason": r.reason, "info": {
                        key: v for key, v in i.items() if not key.startswith("T_")}})
    if ious:
        b, k = np.array(list(ious.values())).T
        rows.append(f"\ncomputed masks against the drive's: building IoU median {np.nanmedian(b):.3f} "
                    f"(p10 {np.nanpercentile(b, 10):.3f}), sky {np.nanmedian(k):.3f} "
                    f"(p10 {np.nanpercentile(k, 10):.3f})")
    print("\n".join(rows))
    (a.out / "frames.json").write_text(json.dumps(out, indent=1, default=float))


def _masks_only(a, frames, priors, vc, camera, cfg, T_true_cam, truth_masks, want) -> None:
    """Per frame: the prior's error and sigmas, the network's masks alone and refined at the prior, scored
    against the truth drive's masks; medians of both."""
    import fusionloc.frame_loop as loop
    from fusionloc.frame_loop import frame_inputs
    from fusionloc.geometry import pose_error
    from fusionloc.segmentation.frames import frame_masks
    from fusionloc.segmentation.refine import band_from_prior, render_prior
    from fusionloc.types import MapFix

    rows = ["| frame | prior err m / deg | sigma_h m / sigma_rot deg | band share | "
            "network building / sky IoU | refined building / sky IoU | masks |",
            "| --- | --- | --- | --- | --- | --- | --- |"]
    both, out = [], []
    for k, frame in enumerate(frames):
        prior = priors.at(frame.t, T_true_cam[k], index=k)
        priors.add_map_fix(MapFix(frame.t, np.full((4, 4), np.nan), np.full((6, 6), np.nan), ok=False,
                                  reason="masks only"))
        if not truth_masks or truth_masks[k] is None:
            continue
        image, _, _ = frame_inputs(frame, camera)
        counts: Counter = Counter()
        m0, s0 = frame_masks(image, None, None, prior.matching, Counter())
        view = loop.prior_view(vc, camera, prior, cfg)
        m1, s1 = frame_masks(image, None, None, prior.matching, counts, prior_view=view)
        r = render_prior(vc, camera, prior.T_world_cam)
        share = float(band_from_prior(r, view.sigma_pos_m, view.sigma_rot_rad,
                                      cov_rot_world=view.cov_rot_world).mean())
        i0, i1 = _ious(truth_masks[k], m0, s0), _ious(truth_masks[k], m1, s1)
        both.append((*i0, *i1))
        dp, dr = pose_error(prior.T_world_cam, T_true_cam[k])
        rows.append(f"| {k} | {dp:.2f} / {np.degrees(dr):.1f} | {_sigma_h(prior):.2f} / {_sigma_rot_deg(prior):.1f} "
                    f"| {share:.2f} | {i0[0]:.3f} / {i0[1]:.3f} | {i1[0]:.3f} / {i1[1]:.3f} | {', '.join(counts)} |")
        out.append({"frame": k, "network": i0, "refined": i1, "band_share": share, "masks": list(counts)})
        if k in want:
            _png(a.out / f"frame{k:02d}.png", image, m1, s1, vc, camera, prior.T_world_cam, T_true_cam[k],
                 prior.T_world_cam)
    if not both:
        raise SystemExit("--masks-only: no frame with a truth mask (give --truth-drive)")
    b0, k0, b1, k1 = np.array(both).T
    for name, b, k in (("network alone", b0, k0), ("refined at the prior", b1, k1)):
        rows.append(f"{name}: building IoU median {np.nanmedian(b):.3f} (p10 {np.nanpercentile(b, 10):.3f}), "
                    f"sky {np.nanmedian(k):.3f} (p10 {np.nanpercentile(k, 10):.3f})")
    print("\n".join(rows))
    (a.out / "masks.json").write_text(json.dumps(out, indent=1, default=float))


if __name__ == "__main__":
    main()
