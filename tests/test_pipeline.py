"""The whole pipeline on a small synthetic drive: run folder contents, metrics, and resume after kill -9."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from fusionloc.config import load_config
from fusionloc.datasets.tum import read_tum
from fusionloc.pipeline import run_pipeline

METRIC_KEYS = {"h_median", "h_rmse", "v_median", "rot_median_deg", "recall", "nees_mean", "availability", "frames"}


def _config(tmp_path: Path, drive: Path, out: Path, **run) -> Path:
    p = tmp_path / f"cfg_{out.name}.toml"
    lines = [f'[drive]\npath = "{drive}"\n', f'[run]\nout = "{out}"\nlods = [2, 3]\n']
    lines += [f"{k} = {json.dumps(v)}\n" for k, v in run.items()]
    lines += ["[rerun]\nsave = true\n"]
    p.write_text("".join(lines))
    return p


@pytest.fixture(scope="module")
def full_run(small_drive, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("run")
    cfg = load_config(_config(tmp, small_drive, tmp / "logs"))
    return run_pipeline(cfg, progress=False)


@pytest.mark.slow
def test_run_folder_holds_everything(full_run, small_drive):
    d = full_run.run_dir
    for name in ("config.toml", "metrics.json", "gnss.csv", "reference.tum", "report.html", "run.rrd", "DONE"):
        assert (d / name).is_file(), name
    assert (d.parent / "latest").resolve() == d.resolve()
    metrics = json.loads((d / "metrics.json").read_text())
    assert set(metrics) == {"lod2", "lod3"}
    n_frames = len(full_run.drive.frames)
    for lod in ("lod2", "lod3"):
        assert set(metrics[lod]) == {"gnss", "ekf", "isam2", "batch"}
        for est, m in metrics[lod].items():
            assert METRIC_KEYS <= set(m), (lod, est)
            assert m["frames"] == n_frames
            traj = read_tum(d / lod / "trajectories" / f"{est}.tum")
            assert len(traj) == n_frames
        records = (d / lod / "frames.jsonl").read_text().splitlines()
        assert len(records) == n_frames
        assert all("ok" in json.loads(r) for r in records)


@pytest.fixture(scope="module")
def canyon_run(tmp_path_factory):
    """A demo-like run: 20 frames of a canyon at the demo's resolution, LoD2 and LoD3, GNSS vs batch."""
    from fusionloc.datasets.synthetic import simulate_drive

    tmp = tmp_path_factory.mktemp("canyon")
    drive = simulate_drive(tmp / "drive", preset="canyon", frames=20, seed=2, width=616, height=514)
    cfg = load_config(_config(tmp, drive, tmp / "logs", estimators=["gnss", "batch"]),
                      {"rerun": {"save": False}, "report": {"enabled": False}})
    return run_pipeline(cfg, progress=False)


@pytest.mark.slow
def test_map_fixes_beat_gnss(canyon_run):
    """The point of the tool: fusing map fixes must beat GNSS alone in a street canyon, with either LoD."""
    m = canyon_run.metrics
    for lod in ("lod2", "lod3"):
        assert m[lod]["batch"]["h_median"] < m[lod]["gnss"]["h_median"], lod
        assert m[lod]["batch"]["availability"] > 0.5, lod


@pytest.mark.slow
def test_killed_run_resumes_to_the_same_metrics(full_run, small_drive, tmp_path):
    out = tmp_path / "logs"
    cfg_path = _config(tmp_path, small_drive, out)
    cmd = [sys.executable, "-m", "fusionloc", "--quiet", "run", str(cfg_path), "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 300
    try:
        while time.time() < deadline and proc.poll() is None:  # kill once a few frames are cached
            if len(list(out.glob("*/lod2/cache/*.json"))) >= 3:
                break
            time.sleep(0.2)
        assert proc.poll() is None, "the run ended before it could be killed"
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    run_dir = (out / "latest").resolve()
    assert not (run_dir / "DONE").exists()
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert (out / "latest").resolve() == run_dir, "the second start must continue the killed run"
    resumed = json.loads((run_dir / "metrics.json").read_text())
    assert resumed == json.loads((full_run.run_dir / "metrics.json").read_text())
