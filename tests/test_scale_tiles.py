"""The frame loop on a tiled city model: the tiles near each frame are held, those passed are let go of."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from fusionloc.citymodel.tiles import TileWindow, WindowCamera, index_tiles, tile_files


@pytest.fixture(scope="module")
def tiled_drive(tmp_path_factory):
    from fusionloc.datasets.drive import load_drive
    from fusionloc.datasets.synthetic import simulate_drive

    out = tmp_path_factory.mktemp("window") / "drive"
    simulate_drive(out, preset="canyon", frames=8, seed=3, width=96, height=80, rate_hz=0.5, tile_size_m=25.0,
                   write_cityjson=False, workers=1)
    folder = out / "models" / "tiles" / "lod2"
    index_tiles(folder)
    drive = load_drive(out)
    return drive.__class__(**{**drive.__dict__, "models": {2: folder}}), folder


def _cfg(radius):
    from fusionloc.config import FusionlocConfig

    cfg = FusionlocConfig()
    return cfg.model_copy(update={"run": cfg.run.model_copy(update={"cull_radius_m": radius})})


def test_window_camera_renders_what_the_corridor_renders(tiled_drive):
    """Along the drive the window camera lets go of the tiles behind, holds fewer than the drive passes, and
    its depth image at each reference pose is the corridor model's wherever that is within the window's reach."""
    from fusionloc.pipeline import load_run_mesh
    from fusionloc.render import VirtualCamera

    drive, folder = tiled_drive
    cam = drive.camera.scaled(0.5)
    corridor = VirtualCamera(load_run_mesh(drive, 2, _cfg(40.0)))
    win = WindowCamera(TileWindow(folder, 40.0, lod=2, project_crs=drive.crs, origin=drive.origin))
    passed: set[str] = set()
    for T_body in drive.reference.poses[::4]:
        T = T_body @ drive.T_body_cam
        win.follow(T[:3, 3])
        passed |= set(win.window.loaded)
        a, b = win.render(cam, T), corridor.render(cam, T)
        hit = b.t_hit < 40.0  # within the window's reach of the camera
        assert hit.mean() > 0.05
        np.testing.assert_allclose(a.depth[hit], b.depth[hit], atol=1e-3)
    assert win.dropped > 0 and win.held < len(passed) <= len(tile_files(folder))


@pytest.mark.slow
def test_frame_loop_moves_the_tile_window(tiled_drive, caplog):
    """A run whose model is a tile folder localises through the window (the tiles passed are let go of)."""
    from fusionloc.pipeline import frame_loop

    drive, _ = tiled_drive
    with caplog.at_level(logging.INFO, logger="fusionloc.pipeline"):
        res = frame_loop(drive, drive.frames, drive.gnss, 2, _cfg(40.0), progress=False)
    assert len(res.records) == len(drive.frames)
    line = [r.getMessage() for r in caplog.records if "tile window" in r.getMessage()]
    assert line, "the frame loop did not use the tile window"
    dropped = int(line[0].rsplit(" ", 1)[1])
    assert dropped > 0, line[0]
