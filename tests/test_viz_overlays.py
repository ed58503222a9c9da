"""What a user judges a fix by: segmentation and the model's outline at the prior and at the fix, in the rerun
recording and in the report's gallery."""

from __future__ import annotations

import base64
import io
import json
import re
from pathlib import Path

import numpy as np
import pytest

from fusionloc.viz.overlays import FIX_COLOUR, PRIOR_COLOUR, draw_overlay, pick_frames, silhouette_strips


def test_outline_follows_the_model_and_leaves_out_the_image_border():
    hit = np.zeros((40, 60), bool)
    hit[0:20, 10:30] = True  # a building reaching the top of the image
    strips = silhouette_strips(hit)
    pts = np.vstack(strips) - 0.5
    assert len(pts) >= 3
    # every vertex on the block's boundary: left x=10, right x=29, bottom y=19
    assert np.all((pts[:, 0] == 10) | (pts[:, 0] == 29) | (pts[:, 1] == 19))
    # no segment runs along the top border
    for s in strips:
        s = s - 0.5
        assert not np.any((s[:-1, 1] == 0) & (s[1:, 1] == 0))
    # a block inside the image is one closed outline
    inner = np.zeros((40, 60), bool)
    inner[5:15, 20:40] = True
    (closed,) = silhouette_strips(inner)
    assert np.allclose(closed[0], closed[-1])


def test_overlay_draws_both_outlines_in_their_colours_over_the_tinted_photo():
    from fusionloc.segmentation import BUILDING, OTHER, SKY, VIEW_COLOURS

    img = np.full((40, 60, 3), 100, np.uint8)
    labels = np.full((40, 60), OTHER, np.uint8)
    labels[:10] = SKY
    labels[20:, :30] = BUILDING
    prior = [np.array([[5.5, 30.5], [55.5, 30.5]])]
    fix = [np.array([[5.5, 15.5], [55.5, 15.5]])]
    out = draw_overlay(img, labels, prior, fix)
    assert tuple(out[15, 30]) == FIX_COLOUR and tuple(out[30, 40]) == PRIOR_COLOUR
    assert np.array_equal(out[38, 50], img[38, 50])  # 'other' is left untinted
    sky = out[3, 30].astype(int)
    assert np.abs(sky - VIEW_COLOURS[SKY]).sum() < np.abs(img[3, 30].astype(int) - VIEW_COLOURS[SKY]).sum()


def test_gallery_picks_worst_median_best_by_error_else_by_sigma():
    recs = [{"frame": k, "ok": True, "pos_error": e, "sigma_pos": [s, s, 1.0]}
            for k, (e, s) in enumerate([(0.5, 3.0), (2.0, 1.0), (1.0, 2.0), (0.1, 4.0), (9.0, 0.5)])]
    recs.append({"frame": 9, "ok": False, "pos_error": 50.0})
    picked = pick_frames(recs)
    assert [r["frame"] for _, r in picked] == [4, 2, 3]
    assert picked[0][0].startswith("worst by error")
    no_ref = [dict(r, pos_error=None) for r in recs]
    assert [r["frame"] for _, r in pick_frames(no_ref)] == [3, 2, 4]  # σ_h 4√2, 2√2, 0.5√2
    assert pick_frames([{"frame": 0, "ok": False}])[0][0] == "no map fix"


@pytest.mark.slow
def test_a_run_records_and_reports_segmentation_and_outlines(tmp_path):
    rr = pytest.importorskip("rerun")
    from fusionloc.config import load_config
    from fusionloc.datasets.synthetic import simulate_drive
    from fusionloc.pipeline import run_pipeline
    from fusionloc.runs import RunFolder

    drive = tmp_path / "canyon"
    simulate_drive(drive, preset="canyon", frames=3, seed=1, width=320, height=256, rate_hz=2.0)
    cfg_path = tmp_path / "run.toml"
    cfg_path.write_text(f'[drive]\npath = "{drive}"\n[run]\nout = "{tmp_path / "logs"}"\nlods = [2]\n'
                        'estimators = ["gnss", "ekf"]\n')
    rrd = tmp_path / "run.rrd"
    res = run_pipeline(load_config(cfg_path), progress=False, rerun_save=rrd)

    chunks: dict[str, list] = {}
    for ch in rr.chunk.RrdReader(rrd).store().stream():
        chunks.setdefault(ch.entity_path, []).append((ch.is_static, ch.to_record_batch()))

    def column(entity, name):
        return [v for _, rb in chunks.get(entity, []) if name in rb.schema.names for v in rb.column(name).to_pylist()]

    base = "/world/lod2/camera/image"
    classes = column("/world", "AnnotationContext:context")
    assert len(classes) == 1  # logged once, static
    labels = {c["class_id"]: c["class_description"]["info"]["label"] for c in classes[0][0]}
    assert labels[0] == "sky" and labels[1] == "building"
    assert all(static for static, rb in chunks["/world"] if "AnnotationContext:context" in rb.schema.names)
    seg = [b for _, rb in chunks[f"{base}/segmentation"] if "SegmentationImage:buffer" in rb.schema.names
           for b in rb.column("SegmentationImage:buffer").to_pylist() if b]
    assert len(seg) == 3
    assert 0 < np.mean(np.asarray(seg[0], np.uint8) == 1) < 1  # the building class covers part of the frame
    for what in ("prior", "fix"):
        strips = [s for s in column(f"{base}/silhouette/{what}", "LineStrips2D:strips") if s]
        assert len(strips) == 3, what
        pts = np.array([p for strip in strips[0] for p in strip])
        assert (pts >= 0).all() and (pts[:, 0] <= 320).all() and (pts[:, 1] <= 256).all()

    run = RunFolder(res.run_dir)
    picked = json.loads(run.gallery_path(2, 0).with_name("gallery.json").read_text())
    assert [p["why"].split()[0] for p in picked] == ["worst", "median", "best"]
    assert all(p["prior_outline"] and p["fix_outline"] for p in picked)
    doc = run.report_path.read_text()
    assert "segmentation and model outline" in doc
    from PIL import Image

    figures = re.findall(r"<figure><img alt='frame \d+' src='data:image/png;base64,([^']+)'", doc)
    assert len(figures) == 3
    img = np.asarray(Image.open(io.BytesIO(base64.b64decode(figures[0]))).convert("RGB"))
    assert img.shape == (256, 320, 3)
    for colour in (PRIOR_COLOUR, FIX_COLOUR):
        assert np.all(img == colour, axis=2).sum() > 50, colour
    assert Path(run.gallery_path(2, picked[0]["frame"])).is_file()
