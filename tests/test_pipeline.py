"""The whole pipeline on a small synthetic drive: run folder contents, metrics, resume after kill -9, and the
run folder's protections (lock, damaged or stale cache entries, failed starts, OS errors, a resumed recording)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from fusionloc import runs
from fusionloc.config import load_config
from fusionloc.pipeline import run_pipeline

METRIC_KEYS = {"h_median", "h_rmse", "v_median", "rot_median_deg", "recall", "nees_mean", "nees_rot_median",
               "nees_pos_median", "availability", "frames"}


def _config(tmp_path: Path, drive: Path, out: Path, **run) -> Path:
    p = tmp_path / f"cfg_{out.name}.toml"
    run = {"out": str(out), "lods": [2, 3], **run}
    lines = [f'[drive]\npath = "{drive}"\n', "[run]\n"]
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
    run = runs.RunFolder(full_run.run_dir)
    for path in (run.config_path, run.metrics_path, run.summary_path, run.gnss_path, run.reference_path,
                 run.report_path, run.rrd_path):
        assert path.is_file(), path
    assert run.done
    assert runs.latest(run.root.parent).root == run.root.resolve()
    metrics = run.read_metrics()
    assert set(metrics) == {"lod2", "lod3"}
    n_frames = len(full_run.drive.frames)
    assert len(run.read_gnss_fixes()) == len(full_run.drive.gnss)
    for lod in (2, 3):
        assert set(metrics[f"lod{lod}"]) == {"gnss", "ekf", "isam2", "batch"}
        trajectories, notes = run.read_trajectories(lod)
        assert set(trajectories) == {"gnss", "ekf", "isam2", "batch"} and not notes
        for est, m in metrics[f"lod{lod}"].items():
            assert METRIC_KEYS <= set(m), (lod, est)
            assert m["frames"] == n_frames
            assert len(trajectories[est]) == n_frames
            assert trajectories[est].cov is None or trajectories[est].cov.shape == (n_frames, 6, 6)
        records, bad = run.read_frames(lod)
        assert len(records) == n_frames and bad == 0
        assert all("ok" in r for r in records)
        assert run.cached_frames(lod) == n_frames
        # the single fixes scored at the geospatial benchmarks' bins, recall over all frames of the drive
        fm = run.read_summary()[f"lod{lod}"].get("fix_metrics")
        n_ok = sum(r["ok"] for r in records)
        if n_ok:
            assert {"0.5m_2deg", "2m_5deg", "5m_10deg"} <= set(fm["recall"])
            assert fm["recall"]["5m_10deg"] <= n_ok / n_frames + 1e-9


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


def _unfinished(out: Path) -> list[runs.RunFolder]:
    return [r for r in runs.run_folders(out) if not r.done]


@pytest.mark.slow
def test_killed_run_resumes_to_the_same_metrics(full_run, small_drive, tmp_path):
    out = tmp_path / "logs"
    cfg_path = _config(tmp_path, small_drive, out)
    cmd = [sys.executable, "-m", "fusionloc", "--quiet", "run", str(cfg_path), "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 300
    try:
        while time.time() < deadline and proc.poll() is None:  # kill once a few frames are cached
            if any(r.cached_frames(2) >= 3 for r in _unfinished(out)):
                break
            time.sleep(0.2)
        assert proc.poll() is None, "the run ended before it could be killed"
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    (killed,) = _unfinished(out)
    assert runs.latest(out) is None, "latest must point only at completed runs"
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert runs.latest(out).root == killed.root.resolve(), "the second start must continue the killed run"
    assert killed.read_metrics() == runs.RunFolder(full_run.run_dir).read_metrics()


def _cli(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fusionloc", "--quiet", *args], capture_output=True, text=True,
                          timeout=600, **kw)


@pytest.mark.slow
def test_a_second_run_into_a_busy_folder_is_refused_in_one_line(small_drive, tmp_path):
    """While a run holds the unfinished folder, a second start of the same run is refused (it would resume and
    corrupt it), naming the folder and the holder's pid."""
    from fusionloc.config import dump_config

    out = tmp_path / "logs"
    cfg_path = _config(tmp_path, small_drive, out)
    with runs.open_run(out, dump_config(load_config(cfg_path))) as busy:
        r = _cli("run", str(cfg_path), "--no-progress")
    assert r.returncode == 2
    (line,) = r.stderr.strip().splitlines()
    assert str(busy.root) in line and f"pid {os.getpid()}" in line
    assert not busy.has_work() and runs.latest(out) is None


@pytest.mark.slow
def test_damaged_cache_entries_are_recomputed_with_a_counted_warning(full_run, tmp_path, caplog):
    import logging
    import shutil

    copy = runs.RunFolder(tmp_path / "run")
    shutil.copytree(full_run.run_dir, copy.root)
    (copy.root / runs.DONE_MARKER).unlink()
    entries = sorted(copy.cache_dir(3).glob("*.json"))
    entries[2].write_bytes(b"")
    entries[5].write_text("{not json")
    cfg = load_config(copy.config_path, {"rerun": {"save": False}, "report": {"enabled": False}})
    with caplog.at_level(logging.WARNING, logger="fusionloc.runs"):
        res = run_pipeline(cfg, run_dir=copy.root, progress=False)
    assert "2 cache entries unreadable, recomputed" in caplog.text
    assert res.metrics == runs.RunFolder(full_run.run_dir).read_metrics()
    assert copy.done and all(json.loads(e.read_text())["record"] for e in entries)


@pytest.mark.slow
def test_a_changed_input_is_recomputed(full_run, small_drive, tmp_path, caplog):
    """An image rewritten since the cache was made: that frame is localised again, the others are reused."""
    import logging
    import shutil

    drive = tmp_path / "drive"
    shutil.copytree(small_drive, drive)  # copy2 keeps the times: the cache still fits the copy
    copy = runs.RunFolder(tmp_path / "run")
    shutil.copytree(full_run.run_dir, copy.root)
    image = sorted((drive / "images").glob("*"))[4]
    st = image.stat()
    os.utime(image, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    cfg = load_config(copy.config_path, {"drive": {"path": str(drive)}, "run": {"lods": [3]},
                                         "rerun": {"save": False}, "report": {"enabled": False}})
    with caplog.at_level(logging.WARNING, logger="fusionloc.runs"):
        res = run_pipeline(cfg, run_dir=copy.root, progress=False)
    assert "lod3/cache: 1 cache entries made from other inputs" in caplog.text
    assert res.metrics["lod3"] == runs.RunFolder(full_run.run_dir).read_metrics()["lod3"]


@pytest.mark.slow
def test_failed_runs_leave_no_folder_and_do_not_move_latest(full_run, small_drive, tmp_path):
    import shutil

    out = tmp_path / "logs"
    shutil.copytree(full_run.run_dir, out / full_run.run_dir.name, symlinks=True)
    runs.point_latest(out, out / full_run.run_dir.name)
    bad_drive = tmp_path / "not_a_drive"
    bad_drive.mkdir()
    for cfg_path in (_config(tmp_path, bad_drive, out),  # the drive fails to load
                     _config(tmp_path, small_drive, out, lods=[1])):  # no LoD1 model: fails in the frame loop
        r = _cli("run", str(cfg_path), "--no-progress")
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert [f.root.name for f in runs.run_folders(out)] == [full_run.run_dir.name]
    assert runs.latest(out).root.name == full_run.run_dir.name


@pytest.mark.slow
def test_a_read_only_or_full_disk_ends_in_one_line_naming_the_path(small_drive, tmp_path):
    import resource

    blocker = tmp_path / "a_file"
    blocker.write_text("in the way")
    r = _cli("run", str(_config(tmp_path, small_drive, blocker / "logs")), "--no-progress")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and str(blocker) in r.stderr, r.stderr

    def small_disk():  # writes beyond 2 kB fail with EFBIG, as on a full disk
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (2048, 2048))

    out = tmp_path / "full"
    r = _cli("run", str(_config(tmp_path, small_drive, out)), "--no-progress", preexec_fn=small_disk)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and str(out) in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


@pytest.mark.slow
def test_a_resumed_run_records_the_cached_frames_whole(full_run, tmp_path):
    """After a resume from the cache the recording still holds every frame's real and virtual image."""
    import shutil

    rr = pytest.importorskip("rerun")
    copy = runs.RunFolder(tmp_path / "run")
    shutil.copytree(full_run.run_dir, copy.root)
    (copy.root / runs.DONE_MARKER).unlink()
    copy.rrd_path.unlink()
    cfg = load_config(copy.config_path, {"report": {"enabled": False}})
    run_pipeline(cfg, run_dir=copy.root, progress=False)

    def rows(path: Path) -> dict[str, int]:
        n: dict[str, int] = {}
        for ch in rr.chunk.RrdReader(path).store().stream():
            if ch.entity_path.endswith(("/image", "/image/virtual")) and not ch.is_static:
                n[ch.entity_path] = n.get(ch.entity_path, 0) + ch.num_rows
        return n

    n_frames = len(full_run.drive.frames)
    resumed = rows(copy.rrd_path)
    assert resumed == rows(runs.RunFolder(full_run.run_dir).rrd_path)
    for lod in (2, 3):
        assert resumed.get(f"/world/lod{lod}/camera/image/virtual") == n_frames, resumed


@pytest.mark.slow
def test_a_drive_without_reference_reports_what_it_can(small_drive, tmp_path):
    """A real drive has no reference: the run completes, prints and writes a summary (fixes used and refused,
    their sigma, GNSS agreement) and a report without error plots."""
    import shutil

    drive = tmp_path / "drive"
    shutil.copytree(small_drive, drive)
    manifest = json.loads((drive / "manifest.json").read_text())
    manifest["reference"] = None
    (drive / "manifest.json").write_text(json.dumps(manifest))
    out = tmp_path / "logs"
    r = _cli("run", str(_config(tmp_path, drive, out, lods=[3], estimators=["gnss", "ekf"])), "--no-progress")
    assert r.returncode == 0, r.stderr
    assert "frames gave a map fix" in r.stdout and "vs GNSS" in r.stdout
    run = runs.latest(out)
    assert run.read_metrics() == {} and run.reference_path.exists() is False
    s = run.read_summary()["lod3"]
    assert s["frames"] == 10 and s["fixes_used"] + sum(s["fixes_refused"].values()) == 10
    assert s["fixes_used"] > 0 and s["fix_sigma_h_median_m"] > 0
    a = s["estimators"]["ekf"]["gnss_agreement"]
    assert a["n"] > 0 and 0 < a["median_m"] < 20
    html = run.report_path.read_text()
    assert "Top view" in html and "Error over time" not in html and "frames with a map fix" in html
