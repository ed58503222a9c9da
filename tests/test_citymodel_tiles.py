"""Tile folders: the index, and a run's model loaded along the drive only (tiles the simulator writes)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fusionloc.citymodel.tiles import index_tiles, load_tiles_near, read_index, tile_files
from fusionloc.errors import InputError


@pytest.fixture(scope="module")
def tiled_drive(tmp_path_factory):
    from fusionloc.datasets.synthetic import simulate_drive

    out = tmp_path_factory.mktemp("tiles") / "drive"
    simulate_drive(out, preset="canyon", frames=4, seed=1, width=64, height=48, rate_hz=0.5, tile_size_m=25.0,
                   write_cityjson=False)
    return out


def _cfg(radius):
    from fusionloc.config import FusionlocConfig

    cfg = FusionlocConfig()
    return cfg.model_copy(update={"run": cfg.run.model_copy(update={"cull_radius_m": radius})})


@pytest.mark.parametrize("kind", ["lod2", "lod3_json"])
def test_index_holds_every_tile_with_its_bbox(tiled_drive, kind):
    from fusionloc.citymodel import model_stats

    folder = tiled_drive / "models" / "tiles" / kind
    index = index_tiles(folder)
    assert read_index(folder)[0] == json.loads((folder / "tiles.json").read_text()) == index
    assert len(index["tiles"]) == len(tile_files(folder)) > 4 and index["crs"] == "EPSG:25832"
    whole = model_stats(tiled_drive / "models" / ("lod2.gml" if kind == "lod2" else "lod3.gml"))[1]
    assert index["buildings"] == whole.buildings
    assert all(t["lods"] == [int(kind[3])] for t in index["tiles"])
    lo = np.min([t["bbox"][0] for t in index["tiles"]], axis=0)
    hi = np.max([t["bbox"][1] for t in index["tiles"]], axis=0)
    assert np.allclose(lo, whole.bbox[0], atol=1e-3) and np.allclose(hi, whole.bbox[1], atol=1e-3)


@pytest.mark.parametrize("lod, kind", [(2, "lod2"), (3, "lod3_json")])
@pytest.mark.slow
def test_run_with_a_tile_folder_loads_the_corridor_only(tiled_drive, lod, kind):
    """The corridor's tiles give exactly the triangles the whole file gives after the same cull."""
    from fusionloc.datasets.drive import load_drive
    from fusionloc.pipeline import load_run_mesh

    folder = tiled_drive / "models" / "tiles" / kind
    index_tiles(folder)
    drive = load_drive(tiled_drive)
    cfg = _cfg(15.0)
    whole = load_run_mesh(drive, lod, cfg)
    tiled = load_run_mesh(drive.__class__(**{**drive.__dict__, "models": {lod: folder}}), lod, cfg)
    key = lambda m: np.sort(np.round(m.vertices[m.triangles].reshape(len(m.triangles), -1), 3), axis=0)  # noqa: E731
    assert tiled.n_triangles == whole.n_triangles > 0
    assert np.array_equal(key(tiled), key(whole))
    _, files = load_tiles_near(folder, drive.reference.positions, 15.0, lod=lod, project_crs=drive.crs,
                               origin=drive.origin)
    assert 0 < len(files) < len(tile_files(folder))  # not every tile: the corridor's


def test_tile_folder_without_index_or_corridor_is_one_line(tiled_drive, tmp_path):
    from fusionloc.datasets.synthetic.city import generate_city
    from fusionloc.datasets.synthetic.facades import lod2
    from fusionloc.datasets.synthetic.tiles import write_tiles

    spec = generate_city(seed=0, length=60.0)
    folder = tmp_path / "t"
    write_tiles(folder, lod2(spec), crs=spec.crs, origin=spec.origin, tile_size_m=50.0)
    track = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    with pytest.raises(InputError, match="model index"):
        load_tiles_near(folder, track, 50.0, lod=2, project_crs=spec.crs, origin=spec.origin)
    index_tiles(folder)
    with pytest.raises(InputError, match="no tile of the index lies within"):
        load_tiles_near(folder, track + 1e5, 50.0, lod=2, project_crs=spec.crs, origin=spec.origin)
    (folder / "tiles.json").write_text(json.dumps({"format": "fusionloc-tile-index", "version": 7}))
    with pytest.raises(InputError, match="version 7"):
        read_index(folder)


def test_model_index_cli(tiled_drive):
    from typer.testing import CliRunner

    from fusionloc.cli import app

    r = CliRunner().invoke(app, ["model", "index", str(tiled_drive / "models" / "tiles" / "lod2")])
    assert r.exit_code == 0, r.output
    assert "tiles" in r.output and "EPSG:25832" in r.output


def test_tile_window_loads_ahead_and_drops_behind(tiled_drive):
    from fusionloc.citymodel.tiles import TileWindow
    from fusionloc.datasets.drive import load_drive

    folder = tiled_drive / "models" / "tiles" / "lod2"
    index_tiles(folder)
    drive = load_drive(tiled_drive)
    w = TileWindow(folder, 10.0, lod=2, project_crs=drive.crs, origin=drive.origin, margin_m=5.0)
    held = []
    for p in drive.reference.positions[::5]:
        w.update(p)
        held.append(set(w.loaded))
        assert w.mesh.n_triangles > 0
    assert held[0] - held[-1], "the tiles at the start are dropped once the drive has passed them"
    assert max(len(h) for h in held) < len(tile_files(folder))
