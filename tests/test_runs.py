"""The run folder on its own (no pipeline): the lock, failed starts, cache entries and their fingerprints."""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from fusionloc import runs
from fusionloc.config import FusionlocConfig
from fusionloc.types import FrameRecord, GnssFix, MapFix


def _fix(t: float = 1.0) -> MapFix:
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 3.0]
    return MapFix(t=t, T_world_cam=T, cov=np.eye(6) * 1e-4, ok=True, reason="", method="m", lod=3,
                  n_correspondences=40, n_inliers=30, residual_rms_px=0.7, sigma0=1.1, iterations=4)


def test_a_second_run_into_a_locked_folder_is_refused_naming_folder_and_pid(tmp_path):
    with runs.open_run(tmp_path, "config") as first:
        assert runs.is_locked(first.root)
        with pytest.raises(runs.RunFolderError) as e:  # it would resume the same unfinished folder
            with runs.open_run(tmp_path, "config"):
                pass
        msg = str(e.value)
        assert str(first.root) in msg and f"pid {os.getpid()}" in msg and "\n" not in msg
        (first.cache_dir(2) / "000000.json").parent.mkdir(parents=True)
        (first.cache_dir(2) / "000000.json").write_text("{}")  # some work, so the folder stays
    assert not runs.is_locked(first.root)
    with runs.open_run(tmp_path, "config") as again:  # released: the next start resumes it
        assert again.root == first.root


def test_a_failed_start_leaves_no_folder_and_latest_untouched(tmp_path):
    with runs.open_run(tmp_path, "a") as done:
        done.finish(1.0, tmp_path)
    with pytest.raises(RuntimeError), runs.open_run(tmp_path, "b"):
        raise RuntimeError("bad drive")
    assert [r.root for r in runs.run_folders(tmp_path)] == [done.root]
    assert runs.latest(tmp_path).root == done.root.resolve()


def test_latest_moves_only_when_a_run_completes(tmp_path):
    with runs.open_run(tmp_path, "a") as run:
        assert runs.latest(tmp_path) is None
        run.finish(1.0, tmp_path)
    assert runs.latest(tmp_path).root == run.root.resolve()


def test_a_completed_folder_written_again_is_not_complete_until_it_finishes(tmp_path):
    with runs.open_run(tmp_path, "a") as run:
        run.finish(1.0, tmp_path)
    with pytest.raises(RuntimeError), runs.open_run(tmp_path, "a", run_dir=run.root):
        assert not run.done
        raise RuntimeError("killed half way")
    assert not run.done and run.root.is_dir()


def test_os_errors_end_in_one_line_naming_the_path(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    with pytest.raises(runs.RunFolderError) as e, runs.os_errors():
        with runs.open_run(blocker / "logs", "config"):
            pass
    assert str(blocker) in str(e.value) and "\n" not in str(e.value)


def test_cache_entry_round_trip_and_damaged_entries_are_recomputed(tmp_path, caplog):
    cache = runs.FrameCache(tmp_path / "cache", "base")
    frame = SimpleNamespace(index=3, t=1.5, image=None, mask=None)
    key = cache.key(frame, np.eye(4))
    fix = _fix()
    entry = runs.record_entry(FrameRecord(t=fix.t, lod=fix.lod, method=fix.method, ok=True, n_inliers=np.int64(30),
                                          sigma0=float("nan"), T_world_cam=fix.T_world_cam, cov=fix.cov))
    record = cache.put(3, key, entry, runs.read_record_entry)
    assert record.n_inliers == 30 and record.sigma0 is None
    hit = cache.get(3, key, runs.read_record_entry)
    assert hit is not None and np.array_equal(hit.T_world_cam, fix.T_world_cam) and hit.to_json() == record.to_json()
    assert cache.get(3, cache.key(frame, np.eye(4) + 1e-3), runs.read_record_entry) is None  # another prior: stale
    for damage in (b"", b"\x00garbage{", b'{"key": "x"}', b"[1, 2]"):
        cache.path(3).write_bytes(damage)
        assert cache.get(3, key, runs.read_record_entry) is None
    cache.path(3).write_text(json.dumps({"key": key, "record": {"t": 1}}))
    assert cache.get(3, key, runs.read_record_entry) is None
    with caplog.at_level(logging.WARNING, logger="fusionloc.runs"):
        cache.report()
    # unreadable: empty, garbage, not an object, a fix without its fields; stale: another prior, another key
    assert "4 cache entries unreadable" in caplog.text and "2 cache entries made from other" in caplog.text


def test_fingerprints_follow_what_changes_a_fix():
    cfg = FusionlocConfig()
    fp = runs.config_fingerprint(cfg)
    assert runs.config_fingerprint(cfg.model_copy(update={"report": cfg.report.model_copy(
        update={"enabled": False})})) == fp
    changed = cfg.model_copy(update={"resection": cfg.resection.model_copy(
        update={"min_inliers": cfg.resection.min_inliers + 1})})
    assert runs.config_fingerprint(changed) != fp

    drive = SimpleNamespace(camera=SimpleNamespace(width=8, height=6, fx=5.0, fy=5.0, cx=4.0, cy=3.0, dist=(0.0,) * 5),
                            T_body_cam=np.eye(4), lever_arm=np.zeros(3), origin=np.zeros(3), crs=None,
                            reference=None, models={})
    gnss = [GnssFix(0.0, np.zeros(3), np.ones(3)), GnssFix(1.0, np.ones(3), np.ones(3))]
    base = runs.inputs_fingerprint(drive, gnss, 3)
    assert runs.inputs_fingerprint(drive, gnss, 3) == base
    assert runs.inputs_fingerprint(drive, gnss[:1], 3) != base
    drive.camera.fx = 5.5
    assert runs.inputs_fingerprint(drive, gnss, 3) != base


def test_an_image_rewritten_changes_its_frame_key(tmp_path):
    image = tmp_path / "000.png"
    image.write_bytes(b"png")
    cache = runs.FrameCache(tmp_path / "cache", "base")
    frame = SimpleNamespace(index=0, t=0.0, image=image, mask=None)
    key = cache.key(frame, np.eye(4))
    st = image.stat()
    os.utime(image, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert cache.key(frame, np.eye(4)) != key


def test_a_tile_rewritten_in_a_model_folder_changes_the_stamp(tmp_path):
    tiles = tmp_path / "tiles"
    (tiles / "a").mkdir(parents=True)
    tile = tiles / "a" / "1.gml"
    tile.write_text("x")
    before = runs.file_stamp(tiles)
    st = tile.stat()
    os.utime(tile, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert runs.file_stamp(tiles) != before


def test_tables_round_trip(tmp_path):
    from fusionloc.types import Trajectory

    run = runs.RunFolder(tmp_path)
    gnss = [GnssFix(0.5, np.array([1.0, 2.0, 3.0]), np.array([0.5, 0.5, 1.0]))]
    run.write_gnss(gnss)
    back = run.read_gnss_fixes()
    assert back[0].t == 0.5 and np.allclose(back[0].position, [1, 2, 3]) and np.allclose(back[0].sigma, [.5, .5, 1])
    poses = np.stack([np.eye(4)] * 3)
    poses[:, 0, 3] = [0.0, 1.0, 2.0]
    run.write_trajectory(3, "batch", Trajectory(np.arange(3.0), poses, np.stack([np.eye(6)] * 3), "batch"))
    trajs, notes = run.read_trajectories(3)
    assert not notes and np.allclose(trajs["batch"].positions[:, 0], [0, 1, 2])
    assert trajs["batch"].cov.shape == (3, 6, 6)
    run.write_frames(3, [FrameRecord(t=0.0, lod=3, method="m", frame=0, ok=True),
                         FrameRecord(t=0.5, lod=3, method="m", frame=1)])
    frames, bad = run.read_frames(3)
    assert bad == 0 and [(r["frame"], r["ok"]) for r in frames] == [(0, True), (1, False)]
    run.write_metrics({"batch": {"h_median": 0.1}}, lod=3)
    assert run.lods() == [3] and run.read_metrics(3) == {"batch": {"h_median": 0.1}}
    assert not list(Path(tmp_path).rglob(".*tmp*"))  # no temporary files left behind
