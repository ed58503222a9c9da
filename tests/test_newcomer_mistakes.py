"""What a newcomer gets wrong with the README's commands ends in one line naming the file or the option and what
to do, never in a traceback or in silently blank output."""

from __future__ import annotations

import json
import shutil
import sys
from types import SimpleNamespace

import numpy as np
import pytest
from _import_data import BUILDING_LO, write_cube_model
from _scene import write_box_drive

from fusionloc import cli

CAMERA = {"width": 64, "height": 48, "fx": 50.0, "fy": 50.0, "cx": 31.5, "cy": 23.5, "dist": [0, 0, 0, 0, 0]}
# 20 m west of the cube, 2 m above its ground, looking east at its west wall
POSE_AT_CUBE = f"{BUILDING_LO[0] - 20} {BUILDING_LO[1] + 5} {BUILDING_LO[2] + 2} 0 0 0"


def _cli(capsys, monkeypatch, *args):
    from fusionloc.counted import COUNTS

    COUNTS.clear()
    monkeypatch.setattr(sys, "argv", ["fusionloc", *map(str, args)])
    code = 0
    try:
        cli.main()
    except SystemExit as e:
        code = e.code or 0
    out = capsys.readouterr()
    return SimpleNamespace(returncode=code, stdout=out.out, stderr=out.err)


def _one_error_line(r) -> str:
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert "Traceback" not in r.stderr
    lines = [x for x in r.stderr.strip().splitlines() if x.startswith("fusionloc: error: ")]
    assert len(lines) == 1, r.stderr
    return lines[0]


@pytest.fixture
def model_and_camera(tmp_path):
    model = write_cube_model(tmp_path / "city.json")
    camera = tmp_path / "camera.json"
    camera.write_text(json.dumps(CAMERA))
    return model, camera


def test_render_at_the_cube_sees_it(model_and_camera, tmp_path, capsys, monkeypatch):
    model, camera = model_and_camera
    r = _cli(capsys, monkeypatch, "render", model, "--camera", camera, "--pose", POSE_AT_CUBE, "--out", tmp_path / "r")
    assert r.returncode == 0, r.stderr
    assert np.load(tmp_path / "r" / "render.npz")["hit"].mean() > 0.05


def test_render_with_a_pose_in_another_crs_says_how_far_off_it_is(model_and_camera, tmp_path, capsys,
                                                                  monkeypatch):
    model, camera = model_and_camera
    # the cube's position in degrees (a GPS reading) where the model is in UTM metres
    r = _cli(capsys, monkeypatch, "render", model, "--camera", camera, "--pose", "11.57 48.15 520 0 0 0",
             "--out", tmp_path / "r")
    line = _one_error_line(r)
    assert "--pose: no pixel sees the model" in line and "m from the model's bounding box" in line
    assert "EPSG:25832" in line and not (tmp_path / "r" / "render.npz").exists()


def test_render_refuses_a_geographic_project_crs(model_and_camera, tmp_path, capsys, monkeypatch):
    model, camera = model_and_camera
    r = _cli(capsys, monkeypatch, "render", model, "--camera", camera, "--pose", POSE_AT_CUBE, "--crs", "EPSG:4326",
             "--out", tmp_path / "r")
    assert "the project CRS 'EPSG:4326' is geographic (degrees)" in _one_error_line(r)


def test_model_info_names_a_wrong_source_crs_as_given(model_and_camera, capsys, monkeypatch):
    r = _cli(capsys, monkeypatch, "model", "info", model_and_camera[0], "--source-crs", "EPGS:25832")
    assert "the source CRS 'EPGS:25832' is not a CRS pyproj knows" in _one_error_line(r)


def test_model_info_may_report_in_degrees(model_and_camera, capsys, monkeypatch):
    r = _cli(capsys, monkeypatch, "model", "info", model_and_camera[0], "--crs", "EPSG:4326", "--json")
    assert r.returncode == 0, r.stderr
    lon, lat = json.loads(r.stdout)["bbox"][0][:2]
    assert 11 < lon < 12.5 and 48 < lat < 48.5


@pytest.fixture(scope="module")
def box_drive(tmp_path_factory):
    return write_box_drive(tmp_path_factory.mktemp("drive") / "d", frames=2, width=64, height=48)


def _broken_copy(box_drive, tmp_path):
    d = tmp_path / "d"
    shutil.copytree(box_drive, d)
    return d


def test_a_drive_in_degrees_is_refused_by_its_manifest(box_drive, tmp_path, capsys, monkeypatch):
    d = _broken_copy(box_drive, tmp_path)
    man = json.loads((d / "manifest.json").read_text())
    man["crs"] = "EPSG:4326"
    (d / "manifest.json").write_text(json.dumps(man))
    line = _one_error_line(_cli(capsys, monkeypatch, "run", d, "--out", tmp_path / "runs", "--no-progress"))
    assert "manifest.json: 'crs': the project CRS 'EPSG:4326' is geographic" in line


@pytest.mark.parametrize("remove,message", [
    ("frames.csv", "frames.csv: file not found (the drive's frame table: columns t,image,mask)"),
    ("camera.json", "camera.json: file not found (the drive's camera"),
])
def test_a_drive_without_a_table_names_it(remove, message, box_drive, tmp_path, capsys, monkeypatch):
    d = _broken_copy(box_drive, tmp_path)
    (d / remove).unlink()
    assert message in _one_error_line(_cli(capsys, monkeypatch, "run", d, "--out", tmp_path / "runs"))


def test_a_camera_without_its_size_names_the_missing_keys(model_and_camera, tmp_path, capsys, monkeypatch):
    model, camera = model_and_camera
    camera.write_text(json.dumps({k: v for k, v in CAMERA.items() if k not in ("width", "cy")}))
    r = _cli(capsys, monkeypatch, "render", model, "--camera", camera, "--pose", POSE_AT_CUBE)
    assert "camera.json: a camera needs width, height, fx, fy, cx, cy; missing: width, cy" in _one_error_line(r)


def test_segment_takes_a_folder_of_photos(tmp_path, capsys, monkeypatch):
    import cv2

    photos = tmp_path / "photos"
    photos.mkdir()
    rng = np.random.default_rng(0)
    for name in ("a.jpg", "b.png"):
        cv2.imwrite(str(photos / name), rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
    (photos / "notes.txt").write_text("not a photo")
    r = _cli(capsys, monkeypatch, "segment", photos, "--out", tmp_path / "masks")
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in (tmp_path / "masks").iterdir()) == ["a_seg.png", "b_seg.png"]  # no overlays
    r = _cli(capsys, monkeypatch, "segment", photos / "a.jpg", "--out", tmp_path / "both", "--overlay")
    assert sorted(p.name for p in (tmp_path / "both").iterdir()) == ["a_overlay.png", "a_seg.png"]


def test_segment_with_a_missing_model_file_says_so(tmp_path, capsys, monkeypatch):
    import cv2

    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((48, 64, 3), np.uint8))
    r = _cli(capsys, monkeypatch, "segment", tmp_path / "a.png", "--out", tmp_path / "m", "--model",
             tmp_path / "mine.onnx")
    line = _one_error_line(r)
    assert "mine.onnx: segmentation model not found" in line and "shipped" not in line


@pytest.mark.parametrize("command", [["demo"], ["run"], ["simulate"], ["import", "photos"], ["import", "rosbag"],
                                     ["model", "info"], ["model", "index"], ["render"], ["segment"],
                                     ["compare-lod"], ["report"], ["evaluate"], ["config", "dump"]])
def test_every_command_the_readme_lists_has_an_example(command, capsys, monkeypatch):
    r = _cli(capsys, monkeypatch, *command, "--help")
    assert r.returncode == 0
    assert "Example" in r.stdout, f"fusionloc {' '.join(command)} --help shows no example"


def test_an_index_written_beside_a_read_only_tile_folder_finds_its_tiles(tmp_path, capsys, monkeypatch):
    from fusionloc.citymodel.tiles import load_tiles_near

    tiles = tmp_path / "state" / "tiles"
    tiles.mkdir(parents=True)
    for k in range(2):
        write_cube_model(tiles / f"t{k}.city.json", lo=BUILDING_LO + [30.0 * k, 0, 0])
    index = tmp_path / "mine" / "tiles.json"
    index.parent.mkdir()
    r = _cli(capsys, monkeypatch, "model", "index", tiles, "--out", index)
    assert r.returncode == 0, r.stderr
    origin = BUILDING_LO.copy()
    mesh, files = load_tiles_near(index, np.array([[5.0, -10.0], [40.0, -10.0]]), 50.0, lod=2,
                                  project_crs="EPSG:25832", origin=origin)
    assert sorted(map(lambda f: f.split("/")[-1], files)) == ["t0.city.json", "t1.city.json"]
    assert np.allclose(mesh.vertices.min(axis=0), [0, 0, 0], atol=1e-6)


def test_an_index_that_cannot_be_written_says_where(tmp_path, capsys, monkeypatch):
    tiles = tmp_path / "tiles"
    tiles.mkdir()
    write_cube_model(tiles / "t0.city.json")
    r = _cli(capsys, monkeypatch, "model", "index", tiles, "--out", tmp_path / "no" / "such" / "tiles.json")
    assert "tiles.json: cannot write the tile index" in _one_error_line(r)


def test_a_wrong_option_value_is_not_blamed_on_the_defaults(box_drive, tmp_path, capsys, monkeypatch):
    line = _one_error_line(_cli(capsys, monkeypatch, "run", box_drive, "--estimators", "ekf,kalman",
                                "--out", tmp_path / "runs"))
    assert "the options: run.estimators" in line and "defaults" not in line and "kalman" in line


def test_a_hand_made_manifest_finds_its_reference_by_its_default_name(box_drive, tmp_path):
    from fusionloc.datasets.drive import load_drive

    d = _broken_copy(box_drive, tmp_path)
    man = json.loads((d / "manifest.json").read_text())
    assert (d / "reference.tum").is_file()
    man.pop("reference")
    (d / "manifest.json").write_text(json.dumps(man))
    assert load_drive(d).reference is not None  # as camera.json, frames.csv and gnss.csv are found
    man["reference"] = None
    (d / "manifest.json").write_text(json.dumps(man))
    assert load_drive(d).reference is None  # null: the drive has none


@pytest.mark.parametrize("option,value,message", [
    ("--crs", "EPSG:4326", "the project CRS 'EPSG:4326' is geographic (degrees)"),
    ("--crs", "UTM32", "the project CRS 'UTM32' is not a CRS pyproj knows"),
    ("--source-crs", "EPSG:99999", "the source CRS 'EPSG:99999' is not a CRS pyproj knows"),
])
def test_model_index_checks_the_crs_it_is_given(option, value, message, tmp_path, capsys, monkeypatch):
    tiles = tmp_path / "tiles"
    tiles.mkdir()
    write_cube_model(tiles / "t0.city.json")
    r = _cli(capsys, monkeypatch, "model", "index", tiles, option, value)
    assert message in _one_error_line(r) and not (tiles / "tiles.json").exists()


def test_photos_for_a_model_that_names_no_crs_take_source_crs(tmp_path, capsys, monkeypatch):
    from _import_data import POINTS, TO_LATLON, noise_image, write_photo

    from fusionloc.datasets.drive import load_drive

    model = write_cube_model(tmp_path / "cube.city.json")
    cj = json.loads(model.read_text())
    del cj["metadata"]  # as many published CityJSON files: the CRS is known to the user, not named
    model.write_text(json.dumps(cj))
    for i, (x, y, z) in enumerate(POINTS):
        lon, lat = TO_LATLON.transform(x, y)
        write_photo(tmp_path / "p" / f"IMG_{i}.jpg", noise_image(seed=i), lat=lat, lon=lon, alt=z,
                    when=f"2024:05:01 14:00:{10 * i:02d}", f35=26)
    line = _one_error_line(_cli(capsys, monkeypatch, "import", "photos", tmp_path / "p", "--model", model,
                                "--out", tmp_path / "d"))
    assert "names no CRS" in line and "--source-crs" in line  # the option the message names exists
    r = _cli(capsys, monkeypatch, "import", "photos", tmp_path / "p", "--model", model, "--out", tmp_path / "d",
             "--source-crs", "EPSG:25832")
    assert r.returncode == 0, r.stderr
    drive = load_drive(tmp_path / "d")
    assert drive.crs == "EPSG:25832" and len(drive.frames) == 3
    assert np.allclose(drive.gnss[0].position[:2] + drive.origin[:2], POINTS[0, :2], atol=0.05)


def test_a_reference_perturbed_prior_without_a_reference_stops_before_any_frame(box_drive, tmp_path, capsys,
                                                                               monkeypatch):
    d = _broken_copy(box_drive, tmp_path)
    man = json.loads((d / "manifest.json").read_text())
    man["reference"] = None  # as a photo drive imported without --reference
    (d / "manifest.json").write_text(json.dumps(man))
    line = _one_error_line(_cli(capsys, monkeypatch, "run", d, "--platform", "handheld", "--prior", "gnss",
                                "--prior-attitude", "reference_perturbed", "--out", tmp_path / "runs"))
    assert "reference_perturbed needs a drive with a reference" in line and "--reference" in line
    assert not (tmp_path / "runs").exists()  # refused before a run folder was made


def test_a_drive_with_its_lod2_model_alone_runs_lod2_once(box_drive, tmp_path, capsys, monkeypatch):
    """The default run.lods = [2, 3] on a drive that has only a LoD2 model (as every imported drive): LoD3
    would repeat LoD2's run on the same file, so it is left out and said so; asked for alone, it runs there."""
    d = _broken_copy(box_drive, tmp_path)
    man = json.loads((d / "manifest.json").read_text())
    man["models"] = {"2": man["models"]["2"]}
    (d / "manifest.json").write_text(json.dumps(man))
    r = _cli(capsys, monkeypatch, "run", d, "--estimators", "gnss,ekf", "--out", tmp_path / "a", "--no-progress")
    assert r.returncode == 0, r.stderr
    assert "LoD3 not run: the drive has no LoD3 model" in r.stderr
    [run] = [p for p in (tmp_path / "a").iterdir() if p.is_dir() and not p.is_symlink()]
    assert set(json.loads((run / "metrics.json").read_text())) == {"lod2"}
    assert "lods = [2]" in (run / "config.toml").read_text()
    r = _cli(capsys, monkeypatch, "run", d, "--lod", "3", "--estimators", "gnss", "--out", tmp_path / "b",
             "--no-progress")
    assert r.returncode == 0 and "LoD3 not run" not in r.stderr, r.stderr
    [run] = [p for p in (tmp_path / "b").iterdir() if p.is_dir() and not p.is_symlink()]
    assert set(json.loads((run / "metrics.json").read_text())) == {"lod3"}


def test_every_reason_model_edges_gives_is_in_the_readme_table():
    """A refused frame's reason in frames.jsonl is what a user looks up in the README's "Why a frame fails"."""
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    source = (root / "fusionloc" / "matching" / "model_edges" / "matcher.py").read_text()
    reasons = set(re.findall(r'_Failed\("([^"]+)"\)', source))
    reasons |= set(re.findall(r'return "(ambiguous fix[^"]*)"', source))
    reasons |= set(re.findall(r'why = [^\n]*"(the two mask orders[^"]*)"', source))
    assert {"jump beyond the gates", "ambiguous fix (a rival pose beyond the fix's sigma)",
            "the two mask orders disagree"} <= reasons
    table = (root / "README.md").read_text().split("### Why a frame fails", 1)[1].split("\n\n", 3)[2]
    missing = sorted(r for r in reasons if f"`{r}`" not in table)
    assert not missing, f"README's 'Why a frame fails' lacks {missing}"
    from fusionloc.frame_loop import HEADING_NOT_BEST  # the heading search's own refusal, reason in brackets

    assert f"`{HEADING_NOT_BEST} (...)`" in table


def test_a_drive_with_its_lod3_model_alone_runs_lod3(box_drive, tmp_path, capsys, monkeypatch, caplog):
    """A LoD3 model alone (an imported LoD3 city) has nothing to run LoD2 on: the default [2, 3] runs LoD3 and
    says why LoD2 is left out; asked for LoD2 alone, one line names the models the drive has."""
    d = _broken_copy(box_drive, tmp_path)
    man = json.loads((d / "manifest.json").read_text())
    man["models"] = {"3": man["models"]["3"]}
    (d / "manifest.json").write_text(json.dumps(man))
    r = _cli(capsys, monkeypatch, "run", d, "--estimators", "gnss", "--out", tmp_path / "a", "--no-progress")
    assert r.returncode == 0, r.stderr
    assert "LoD2 not run: the drive has no model at LoD2 or below" in r.stderr
    assert "it has LoD 3; run.generalize_lod3_to_lod2 = true derives a LoD2 from the LoD3" in caplog.text
    [run] = [p for p in (tmp_path / "a").iterdir() if p.is_dir() and not p.is_symlink()]
    assert set(json.loads((run / "metrics.json").read_text())) == {"lod3"}
    line = _one_error_line(_cli(capsys, monkeypatch, "run", d, "--lod", "2", "--out", tmp_path / "b", "--no-progress"))
    assert "no city model for LoD 2 (have [3])" in line


def test_a_run_that_searches_the_heading_says_so(box_drive, tmp_path, capsys, monkeypatch, caplog):
    """Handheld photos with the attitude unknown: the frontend searches the heading of every frame, and the
    run warns (counted) that only the image checks it, naming the option that gives it."""
    r = _cli(capsys, monkeypatch, "run", box_drive, "--platform", "handheld", "--lod", "2", "--estimators", "gnss",
             "--out", tmp_path / "a", "--no-progress")
    assert r.returncode == 0, r.stderr
    assert "2 x heading unknown: searched in every frame" in r.stderr
    assert "--prior-heading gives the heading" in caplog.text
