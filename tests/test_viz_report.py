"""The HTML report from a synthetic but consistent run folder: every embedded image decodes and is not blank."""

from __future__ import annotations

import base64
import io
import json
import re
from pathlib import Path

import numpy as np
import pytest

from fusionloc.evaluation import evaluate
from fusionloc.geometry import body_pose_from_heading, se3_exp
from fusionloc.runs import RunFolder
from fusionloc.types import FrameRecord, SemanticMesh, SurfaceClass, Trajectory

#: horizontal noise per estimator (m) at LoD2; LoD3 halves it
NOISE = {"gnss": 4.0, "ekf": 0.8, "isam2": 0.4, "batch": 0.25}


def box_city(n_per_side: int = 6) -> SemanticMesh:
    """Flat-roofed boxes (walls, roof, ground) on both sides of a street along +x (y = 0)."""
    verts, tris, cls = [], [], []
    for side in (-1, 1):
        for k in range(n_per_side):
            x0, y0 = 20.0 * k, side * 8.0 + (0 if side > 0 else -12.0)
            w, d, h = 16.0, 12.0, 10.0 + 4 * (k % 3)
            c = np.array([[x0, y0, 0], [x0 + w, y0, 0], [x0 + w, y0 + d, 0], [x0, y0 + d, 0]], float)
            top = c + [0, 0, h]
            base = len(verts) and sum(len(v) for v in verts)
            verts.append(np.vstack([c, top]))
            for i in range(4):  # walls
                j = (i + 1) % 4
                tris += [[base + i, base + j, base + 4 + j], [base + i, base + 4 + j, base + 4 + i]]
                cls += [SurfaceClass.WALL] * 2
            tris += [[base + 4, base + 5, base + 6], [base + 4, base + 6, base + 7]]
            cls += [SurfaceClass.ROOF] * 2
            tris += [[base, base + 2, base + 1], [base, base + 3, base + 2]]
            cls += [SurfaceClass.GROUND] * 2
    n = len(tris)
    z = np.zeros(n, np.int32)
    return SemanticMesh(np.vstack(verts), np.asarray(tris, np.int32), np.asarray(cls, np.uint8), z, z,
                        np.full(n, 2, np.uint8))


def street_drive(n: int = 40, rate: float = 2.0) -> Trajectory:
    t = np.arange(n) / rate
    x = 3.0 * t * rate * 0.5 * 2  # 3 m per frame
    y = 0.6 * np.sin(x / 25.0)
    yaw = np.arctan2(np.gradient(y), np.gradient(x))
    return Trajectory(t, np.stack([body_pose_from_heading(np.array([x[k], y[k], 1.6]), yaw[k])
                                   for k in range(n)]), name="reference")


def make_run_folder(run_dir: Path, seed: int = 0) -> tuple[Path, dict]:
    """A run folder written with fusionloc.runs, from a synthetic drive with known estimator noise."""
    from fusionloc.types import GnssFix

    rng = np.random.default_rng(seed)
    ref = street_drive()
    run = RunFolder(run_dir)
    run.write_reference(ref)
    run.write_config('[run]\nestimators = ["gnss", "ekf", "isam2", "batch"]\n')
    g = ref.positions + rng.normal(size=(len(ref), 3)) * [4.0, 4.0, 6.0] + [3.0, -2.0, 0.0]
    run.write_gnss([GnssFix(float(t), p, np.array([5.0, 5.0, 8.0])) for t, p in zip(ref.t, g)])
    metrics: dict = {}
    for lod in (2, 3):
        scale = 1.0 if lod == 2 else 0.5
        ok = rng.random(len(ref)) > (0.3 if lod == 2 else 0.15)
        per = {}
        for name, sigma in NOISE.items():
            s = sigma * (1.0 if name == "gnss" else scale)
            cov = np.diag([np.radians(0.3 * s)] * 3 + [s, s, 0.5 * s]) ** 2
            L = np.linalg.cholesky(cov)
            poses = np.stack([T @ se3_exp(-(L @ rng.normal(size=6))) for T in ref.poses])
            traj = Trajectory(ref.t.copy(), poses, None if name == "gnss" else np.repeat(cov[None], len(ref), axis=0),
                              name)
            run.write_trajectory(lod, name, traj)
            per[name] = evaluate(traj, ref, availability=0.0 if name == "gnss" else float(ok.mean()))
        metrics[f"lod{lod}"] = per
        records = []
        for k, t in enumerate(ref.t):
            nf = int(rng.integers(400, 900) * (1.6 if lod == 3 else 1.0))
            records.append({"frame": k, "t": float(t), "lod": lod, "method": "model_edges", "ok": bool(ok[k]),
                            "reason": "" if ok[k] else "too few inliers (12 < 20)", "n_features": nf,
                            "n_matched": nf // 2, "n_off_model": nf // 10,
                            "n_inliers": int(nf * 0.2) if ok[k] else 12, "residual_rms_px": 1.2,
                            "pos_error": float(abs(rng.normal()) * 0.3 * scale) if ok[k] else None,
                            "rot_error_deg": float(abs(rng.normal()) * 0.2 * scale) if ok[k] else None,
                            "prior_pos_error": 1.5})
        run.write_frames(lod, [FrameRecord.from_json(r) for r in records])
        run.write_metrics(per, lod)
    run.write_metrics(metrics)
    return run_dir, metrics


def _images(html_text: str) -> list[np.ndarray]:
    import matplotlib.image as mpimg

    out = []
    for b64 in re.findall(r"src='data:image/png;base64,([A-Za-z0-9+/=]+)'", html_text):
        out.append(mpimg.imread(io.BytesIO(base64.b64decode(b64)), format="png"))
    return out


@pytest.mark.slow
def test_report_is_self_contained_with_non_blank_figures_and_the_tables(tmp_path):
    from fusionloc.viz.report import write_report

    run_dir, metrics = make_run_folder(tmp_path / "logs" / "2026-01-01_00-00-00")
    out = write_report(run_dir, box_city())
    assert out == RunFolder(run_dir).report_path and out.is_file()
    text = out.read_text()
    # self-contained: no link to any file or URL except embedded data
    assert not re.search(r"src=['\"](?!data:)", text) and "<link" not in text
    imgs = _images(text)
    # top view, error over time, CDF, NEES, features
    assert len(imgs) == 5
    assert text.count("<img") == len(imgs)
    for img in imgs:
        assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 200
        assert float(img[..., :3].std()) > 0.01
    # the top view shows the red roofs of the footprints (the class colour, alpha-blended on white)
    top = imgs[0][..., :3]
    reddish = (top[..., 0] > 0.75) & (top[..., 1] < 0.7) & (top[..., 2] < 0.7)
    assert reddish.mean() > 0.01
    # the tables: every LoD and estimator with its horizontal median as evaluated
    for lod_key, per in metrics.items():
        for name, m in per.items():
            assert f"<td>{lod_key.replace('lod', 'LoD')}</td><td>{name}</td>" in text
            assert f"{m['h_median']:.3f}" in text
            if m.get("nees_pos_median") is not None:  # the NEES's parts beside the 6-DoF mean
                assert f"<td>{m['nees_pos_median']:.2f}</td>" in text
    assert "NEES pos. median (3 DoF)" in text
    assert "model_edges" in text and "too few inliers" in text


def test_report_without_reference_or_mesh_still_written(tmp_path):
    from fusionloc.viz.report import write_report

    run_dir, _ = make_run_folder(tmp_path / "run")
    RunFolder(run_dir).reference_path.unlink()
    text = write_report(run_dir, None).read_text()
    imgs = _images(text)
    assert len(imgs) == 2  # top view and features; no errors without a reference
    assert all(float(i[..., :3].std()) > 0.01 for i in imgs)
    assert "no reference trajectory" in text


if __name__ == "__main__":  # a sample report and its PNGs to look at: python tests/test_viz_report.py [DIR] (logs/)
    import sys

    from fusionloc.viz.report import write_report

    d = Path(sys.argv[1] if len(sys.argv) > 1 else Path(__file__).resolve().parents[1] / "logs" / "sample_report")
    import shutil

    shutil.rmtree(d, ignore_errors=True)
    rd, _ = make_run_folder(d / "run")
    html_text = write_report(rd, box_city()).read_text()
    for k, b64 in enumerate(re.findall(r"src='data:image/png;base64,([A-Za-z0-9+/=]+)'", html_text)):
        (d / f"fig{k}.png").write_bytes(base64.b64decode(b64))
    print(d)


@pytest.mark.slow
def test_report_and_evaluate_commands(tmp_path):
    import typer
    from typer.testing import CliRunner

    from fusionloc.datasets.tum import read_tum
    from fusionloc.viz.commands import register

    app = typer.Typer()
    register(app)
    run_dir, metrics = make_run_folder(tmp_path / "run")
    r = CliRunner().invoke(app, ["report", str(run_dir), "--no-model"])
    assert r.exit_code == 0, r.output
    run = RunFolder(run_dir)
    assert run.report_path.is_file() and len(_images(run.report_path.read_text())) == 5

    tum = run.trajectory_path(3, "batch")
    r = CliRunner().invoke(app, ["evaluate", str(tum), str(run.reference_path), "--json",
                                 "--cov", str(run.covariance_path(3, "batch"))])
    assert r.exit_code == 0, r.output
    m = json.loads(r.output)
    assert m["h_median"] == pytest.approx(metrics["lod3"]["batch"]["h_median"], abs=1e-6)
    assert m["nees_mean"] == pytest.approx(metrics["lod3"]["batch"]["nees_mean"], rel=1e-3)
    assert m["frames"] == len(read_tum(tum))


def test_feature_bars_count_the_frames_with_a_fix_where_most_fail(tmp_path):
    """Where most frames fail, the median of matches and inliers over all frames is 0 and the bars vanish (a
    rehearsal found so): they are over the frames that gave a fix, the features over all, and the counts kept."""
    from fusionloc.viz.figures import feature_medians, fig_features
    from fusionloc.viz.report import LodRun, RunData

    rows = [{"frame": k, "t": float(k), "lod": 2, "method": "model_edges", "ok": k == 3, "n_features": 500 + k,
             "n_matched": 200 if k == 3 else 0, "n_inliers": 80 if k == 3 else 0} for k in range(6)]
    run = RunData(tmp_path, None, None, {2: LodRun(2, frames=rows)}, {}, "", [])
    g = feature_medians(run)[("model_edges", 2)]
    assert (g["matched"], g["inliers"], g["fixes"], g["frames"]) == (200.0, 80.0, 1, 6)
    assert g["features"] == 502.5
    none_ok = RunData(tmp_path, None, None, {2: LodRun(2, frames=[dict(r, ok=False) for r in rows])}, {}, "", [])
    assert feature_medians(none_ok)[("model_edges", 2)]["inliers"] == 0.0
    assert fig_features(run) and fig_features(none_ok)  # both draw
