"""Runs on Dask (LocalCluster): the same metrics as serial runs, for parallel drives and offline frame chunks."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

import numpy as np
import pytest

from fusionloc.errors import FusionlocError


@pytest.fixture(scope="module")
def tiny_drives(tmp_path_factory) -> list[Path]:
    """Two 4-frame canyon drives (160x128, seeds 0 and 1)."""
    from fusionloc.datasets.synthetic import simulate_drive

    tmp = tmp_path_factory.mktemp("dask_drives")
    drives = [tmp / f"canyon{s}" for s in (0, 1)]
    for seed, d in enumerate(drives):
        simulate_drive(d, preset="canyon", frames=4, seed=seed, width=160, height=128, rate_hz=2.0)
    return drives


def _cfg(drive: Path, out: Path, prior: str = "causal"):
    from fusionloc.config import load_config

    return load_config(None, {"drive": {"path": str(drive)},
                              "run": {"prior": prior, "lods": [2], "estimators": ["gnss", "ekf", "batch"],
                                      "out": str(out)},
                              "rerun": {"save": False}, "report": {"enabled": False}})


def _assert_same_metrics(a: dict, b: dict, tol: float = 1e-3) -> None:
    assert a.keys() == b.keys()
    for lod in a:
        assert a[lod].keys() == b[lod].keys()
        for est in a[lod]:
            for key in ("h_median", "h_rmse", "v_median", "rot_median_deg", "availability"):
                x, y = a[lod][est].get(key), b[lod][est].get(key)
                assert (x is None) == (y is None), (lod, est, key)
                if x is not None:
                    assert abs(x - y) <= tol, (lod, est, key, x, y)


def _metrics(run_dir: Path) -> dict:
    return json.loads((Path(run_dir) / "metrics.json").read_text())


def test_chunks_cover_the_frames_once():
    from fusionloc.distributed import chunk_bounds

    for n, k in [(4, 2), (10, 4), (3, 8), (1, 1), (1000, 7)]:
        b = chunk_bounds(n, k)
        assert b[0][0] == 0 and b[-1][1] == n
        assert all(b1 == a2 for (_, b1), (a2, _) in zip(b[:-1], b[1:]))
        sizes = [y - x for x, y in b]
        assert min(sizes) >= 1 and max(sizes) - min(sizes) <= 1


def test_a_glob_that_matches_nothing_is_one_clear_error(tmp_path):
    from fusionloc.distributed import expand_targets

    (tmp_path / "d1").mkdir()
    (tmp_path / "d2").mkdir()
    assert expand_targets([str(tmp_path / "d*")]) == [tmp_path / "d1", tmp_path / "d2"]
    with pytest.raises(FusionlocError, match="matches no drive"):
        expand_targets([str(tmp_path / "nothing*")])


@pytest.mark.slow
def test_offline_chunks_on_two_workers_equal_the_serial_offline_run(tiny_drives, tmp_path):
    from fusionloc.distributed import run_drives
    from fusionloc.pipeline import run_pipeline

    serial = run_pipeline(_cfg(tiny_drives[0], tmp_path / "serial", "offline"), progress=False)
    [par] = run_drives([_cfg(tiny_drives[0], tmp_path / "dask", "offline")], workers=2)
    assert par.frames == 4
    _assert_same_metrics(_metrics(par.run_dir), _metrics(serial.run_dir))
    for a, b in zip(sorted((serial.run_dir / "lod2" / "cache").glob("*.json")),
                    sorted((par.run_dir / "lod2" / "cache").glob("*.json"))):
        fa, fb = json.loads(a.read_text())["record"], json.loads(b.read_text())["record"]
        assert fa["ok"] == fb["ok"]
        if fa["ok"]:
            assert np.allclose(fa["T_world_cam"], fb["T_world_cam"], atol=1e-3)
    assert any(json.loads(p.read_text())["record"]["ok"] for p in (par.run_dir / "lod2" / "cache").glob("*.json"))
    assert len((par.run_dir / "lod2" / "frames.jsonl").read_text().splitlines()) == 4


@pytest.mark.slow
def test_two_drives_in_one_call_equal_two_separate_runs(tiny_drives, tmp_path):
    from typer.testing import CliRunner

    from fusionloc.cli import app
    from fusionloc.config import dump_config
    from fusionloc.pipeline import run_pipeline

    targets = []
    for k, d in enumerate(tiny_drives):
        cfg = _cfg(d, tmp_path / "dask")
        targets.append(tmp_path / f"drive{k}.toml")
        targets[-1].write_text(dump_config(cfg))
    r = CliRunner().invoke(app, ["run", *map(str, targets), "--workers", "2"])
    assert r.exit_code == 0, r.output
    runs = sorted(p for p in (tmp_path / "dask").iterdir() if p.is_dir() and (p / "DONE").exists()
                  and not p.is_symlink())
    assert len(runs) == 2
    by_drive = {tomllib.loads((p / "config.toml").read_text())["drive"]["path"]: p for p in runs}
    for d in tiny_drives:
        alone = run_pipeline(_cfg(d, tmp_path / "serial"), progress=False)
        _assert_same_metrics(_metrics(by_drive[str(d)]), _metrics(alone.run_dir))


@pytest.mark.slow
def test_a_killed_worker_loses_no_frame_and_the_run_resumes(tiny_drives, tmp_path):
    """The worker running the drive is killed once its first frame is cached: the scheduler runs the task
    again on the restarted worker, which resumes from the cache to the serial run's metrics."""
    from fusionloc.distributed import choose_run_dir, dask_client, submit_drive
    from fusionloc.pipeline import run_pipeline

    cfg = _cfg(tiny_drives[1], tmp_path / "dask")
    run_dir = choose_run_dir(cfg)
    killed = []
    with dask_client(workers=1) as client:
        pids = list(client.run(os.getpid).values())
        fut = submit_drive(client, cfg, run_dir)

        def kill_after_first_frame():
            deadline = time.time() + 300
            while time.time() < deadline and not fut.done():
                if list((run_dir / "lod2" / "cache").glob("*.json")):
                    os.kill(pids[0], signal.SIGKILL)
                    killed.append(len(list((run_dir / "lod2" / "cache").glob("*.json"))))
                    return
                time.sleep(0.05)

        watcher = threading.Thread(target=kill_after_first_frame)
        watcher.start()
        res = fut.result(timeout=600)
        watcher.join()
    assert killed and killed[0] < 4, "the worker finished before it could be killed"
    assert res.frames == 4
    alone = run_pipeline(_cfg(tiny_drives[1], tmp_path / "serial"), progress=False)
    _assert_same_metrics(_metrics(run_dir), _metrics(alone.run_dir))


@pytest.mark.slow
def test_a_broken_drive_on_a_worker_is_one_line_naming_it(tmp_path):
    from typer.testing import CliRunner

    from fusionloc.cli import app

    broken = tmp_path / "broken_drive"
    broken.mkdir()
    (broken / "manifest.json").write_text("{not json")
    r = CliRunner().invoke(app, ["run", str(broken), "--workers", "1", "--out", str(tmp_path / "logs")])
    assert r.exit_code != 0
    assert isinstance(r.exception, FusionlocError)  # the CLI prints it as one line
    assert "broken_drive/manifest.json" in str(r.exception)
    assert "Traceback" not in r.output
