"""`fusionloc import photos`: drive folders from JPEGs whose EXIF the tests write with Pillow."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from _import_data import CRS, POINTS, TO_LATLON, TO_UTM, noise_image, write_cube_model, write_photo  # noqa: E402

from fusionloc.datasets.drive import load_drive
from fusionloc.datasets.importers.photos import import_photos
from fusionloc.errors import InputError


def _photos_at(folder: Path, xyz, **kw) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for i, (x, y, z) in enumerate(xyz):
        lon, lat = TO_LATLON.transform(x, y)
        out.append(write_photo(folder / f"IMG_{i:04d}.jpg", noise_image(seed=i), lat=lat, lon=lon, alt=z,
                               when=f"2024:05:01 14:00:{10 * i:02d}", subsec=f"{25 * i:03d}", **kw))
    return out




def test_gnss_positions_are_the_pyproj_transform_of_the_exif(tmp_path):
    model = write_cube_model(tmp_path / "cube.city.json")
    files = _photos_at(tmp_path / "photos", POINTS, h_error=2.5)
    res = import_photos(tmp_path / "photos", model, tmp_path / "drive")
    drive = load_drive(tmp_path / "drive")
    assert res.frames == 3 and len(drive.frames) == 3 and drive.crs == CRS and drive.reference is None
    got = np.array([g.position for g in drive.gnss]) + drive.origin
    from PIL import Image

    for f, p in zip(files, got):
        gps = Image.open(f).getexif().get_ifd(0x8825)
        lat = sum(float(v) / 60 ** k for k, v in enumerate(gps[2]))
        lon = sum(float(v) / 60 ** k for k, v in enumerate(gps[4]))
        x, y = TO_UTM.transform(lon, lat)
        assert np.hypot(p[0] - x, p[1] - y) < 0.01
    assert np.abs(got[:, :2] - POINTS[:, :2]).max() < 0.01
    assert np.abs(got[:, 2] - POINTS[:, 2]).max() < 0.01  # EXIF heights agree with ground + eye height: kept
    assert np.allclose([g.sigma[0] for g in drive.gnss], 2.5)
    # time: DateTimeOriginal + SubSecTimeOriginal, OffsetTimeOriginal +02:00 -> UTC
    assert np.allclose([f.t for f in drive.frames], [0.0, 10.025, 20.05], atol=1e-6)
    assert np.allclose([g.t for g in drive.gnss], [f.t for f in drive.frames])
    assert drive.meta["t0_utc"] == "2024-05-01T12:00:00+00:00"
    assert drive.meta["platform"] == "handheld" and drive.meta["focal"]["uncertain"] is True
    assert np.allclose(drive.lever_arm, 0) and np.allclose(drive.T_body_cam[:3, 2], [1, 0, 0])


def test_orientation_and_working_size(tmp_path):
    from PIL import Image

    model = write_cube_model(tmp_path / "cube.city.json")
    (tmp_path / "photos").mkdir()
    rgb = np.zeros((400, 600, 3), np.uint8)
    rgb[:40, :40] = (255, 0, 0)  # red stored top-left corner
    lon, lat = TO_LATLON.transform(*POINTS[0, :2])
    write_photo(tmp_path / "photos" / "a.jpg", rgb, lat=lat, lon=lon, alt=521.5, orientation=6, f35=26)
    import_photos(tmp_path / "photos", model, tmp_path / "drive", max_side=300)
    drive = load_drive(tmp_path / "drive")
    img = np.asarray(Image.open(drive.frames[0].image))
    cam = drive.camera
    assert img.shape[:2] == (300, 200) and (cam.width, cam.height) == (200, 300)
    # orientation 6 turns the stored image 90 degrees clockwise: its top-left corner goes to the top right
    assert img[5, -5, 0] > 200 and img[5, -5, 1] < 60 and img[5, 5, 0] < 60
    f_full = 26 * np.hypot(600, 400) / np.hypot(36, 24)  # the 35 mm equivalent is defined on the diagonal
    assert cam.fx == pytest.approx(f_full * 0.5, rel=1e-6) and cam.fy == pytest.approx(f_full * 0.5, rel=1e-6)
    assert cam.cx == pytest.approx(99.5) and cam.cy == pytest.approx(149.5)


def test_focal_from_sensor_resolution_and_calibration(tmp_path):
    import cv2

    model = write_cube_model(tmp_path / "cube.city.json")
    _photos_at(tmp_path / "p", POINTS[:2], f35=None, focal_mm=4.25, plane_px_per_mm=150.0)
    import_photos(tmp_path / "p", model, tmp_path / "d1", max_side=0)
    assert load_drive(tmp_path / "d1").camera.fx == pytest.approx(4.25 * 150.0)

    fs = cv2.FileStorage(str(tmp_path / "calib.yaml"), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 1200)
    fs.write("image_height", 800)
    fs.write("camera_matrix", np.array([[1000.0, 0, 601.0], [0, 1002.0, 398.0], [0, 0, 1]]))
    fs.write("distortion_coefficients", np.array([[0.05, -0.01, 0.001, -0.002, 0.0]]))
    fs.release()
    import_photos(tmp_path / "p", model, tmp_path / "d2", calibration=tmp_path / "calib.yaml", max_side=0)
    d2 = load_drive(tmp_path / "d2")
    c = d2.camera  # a calibration at twice the photos' size is scaled to them
    assert (c.width, c.height) == (600, 400) and c.fx == pytest.approx(500.0) and c.fy == pytest.approx(501.0)
    assert c.cx == pytest.approx((601.0 + 0.5) / 2 - 0.5) and c.dist[0] == pytest.approx(0.05)
    assert d2.meta["focal"]["uncertain"] is False


def test_height_from_the_model_ground_where_exif_is_missing_or_wrong(tmp_path):
    model = write_cube_model(tmp_path / "cube.city.json")
    pts = POINTS.copy()
    pts[1, 2] = 568.0  # an ellipsoidal height written as if above sea level: 46 m high
    files = _photos_at(tmp_path / "p", pts)
    lon, lat = TO_LATLON.transform(*pts[0, :2])
    write_photo(files[0], noise_image(), lat=lat, lon=lon, alt=None, when="2024:05:01 14:00:00")
    import_photos(tmp_path / "p", model, tmp_path / "auto")
    z = np.array([g.position[2] for g in load_drive(tmp_path / "auto").gnss]) + 0.0
    drive = load_drive(tmp_path / "auto")
    z = z + drive.origin[2]
    assert z[0] == pytest.approx(521.5) and z[1] == pytest.approx(521.5) and z[2] == pytest.approx(521.7, abs=0.01)
    assert drive.gnss[0].sigma[2] == pytest.approx(1.0)
    import_photos(tmp_path / "p", model, tmp_path / "exif", height="exif", force=True)
    z = np.array([g.position[2] for g in load_drive(tmp_path / "exif").gnss]) + drive.origin[2]
    assert z[0] == pytest.approx(521.5) and z[1] == pytest.approx(568.0, abs=0.01)  # no altitude: ground still


def test_photos_without_gps_are_counted_and_skipped(tmp_path, caplog):
    model = write_cube_model(tmp_path / "cube.city.json")
    _photos_at(tmp_path / "p", POINTS[:2])
    write_photo(tmp_path / "p" / "nogps.jpg", noise_image(), when="2024:05:01 14:00:05")
    (tmp_path / "p" / "broken.jpg").write_bytes(b"not a jpeg")
    lon, lat = TO_LATLON.transform(*POINTS[2, :2])
    cut = write_photo(tmp_path / "p" / "truncated.jpg", noise_image(), lat=lat, lon=lon, alt=521.5,
                      when="2024:05:01 14:01:00")
    cut.write_bytes(cut.read_bytes()[: cut.stat().st_size // 2])  # EXIF intact, pixels cut off
    write_photo(tmp_path / "p" / "portrait.jpg", noise_image(), lat=lat, lon=lon, alt=521.5, orientation=6,
                when="2024:05:01 14:02:00")  # another camera: the drive holds one
    res = import_photos(tmp_path / "p", model, tmp_path / "d")
    assert res.frames == 2 and res.skipped == 4 and len(load_drive(tmp_path / "d").gnss) == 2
    assert "1 no GPS" in res.warnings and "2 unreadable" in res.warnings and "1 other camera" in res.warnings
    assert any("nogps.jpg: no EXIF GPSLatitude" in r.message for r in caplog.records)


def test_bad_photo_folders_end_in_one_line(tmp_path, capsys, monkeypatch):
    from fusionloc import cli

    model = write_cube_model(tmp_path / "cube.city.json")
    (tmp_path / "p").mkdir()
    write_photo(tmp_path / "p" / "nogps.jpg", noise_image())
    argv = ["fusionloc", "import", "photos", str(tmp_path / "p"), "--model", str(model), "--out", str(tmp_path / "d")]
    monkeypatch.setattr(sys, "argv", argv)
    with pytest.raises(SystemExit) as ex:
        cli.main()
    err = capsys.readouterr().err
    assert ex.value.code == 2 and "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.startswith("fusionloc: error")]
    assert len(lines) == 1 and str(tmp_path / "p") in lines[0] and "no usable photo" in lines[0]
    assert "1 no GPS" in lines[0]
    _photos_at(tmp_path / "ok", POINTS)
    (tmp_path / "ref.tum").write_text("0.0 691000 5335000 521 0 0 0 1\n1.0 691001 5335000 521 0 0 0 1\n")
    with pytest.raises(InputError, match="ref.tum: the reference's times .* must be UTC seconds"):
        import_photos(tmp_path / "ok", model, tmp_path / "d", reference=tmp_path / "ref.tum")
    far = _photos_at(tmp_path / "far", [[700000.0, 5335000.0, 520.0]])
    with pytest.raises(InputError, match="km outside the city model"):
        import_photos(far[0].parent, model, tmp_path / "d")


def test_a_reference_in_another_crs_is_refused(tmp_path):
    import datetime as dt

    model = write_cube_model(tmp_path / "cube.city.json")
    _photos_at(tmp_path / "photos", POINTS)
    import_photos(tmp_path / "photos", model, tmp_path / "d")
    drive = load_drive(tmp_path / "d")
    t0 = dt.datetime.fromisoformat(drive.meta["t0_utc"]).timestamp()
    xyz = np.array([g.position for g in drive.gnss]) + drive.origin
    rows = [f"{t0 + f.t:.3f} {x} {y} {z} 0 0 0 1" for f, (x, y, z) in zip(drive.frames, xyz)]
    (tmp_path / "ok.tum").write_text("\n".join(rows) + "\n")
    import_photos(tmp_path / "photos", model, tmp_path / "d2", reference=tmp_path / "ok.tum")
    # the same poses as a Gauss-Krueger zone 4 user would give them against this UTM model: 3777 km east
    far = [f"{t0 + f.t:.3f} {x + 3_776_955.0} {y} {z} 0 0 0 1" for f, (x, y, z) in zip(drive.frames, xyz)]
    (tmp_path / "gk.tum").write_text("\n".join(far) + "\n")
    with pytest.raises(InputError, match=r"gk.tum: the reference lies 3777.0 km from the photos' GNSS positions"):
        import_photos(tmp_path / "photos", model, tmp_path / "d3", reference=tmp_path / "gk.tum")


@pytest.mark.slow
def test_an_imported_photo_drive_runs(small_drive, tmp_path, monkeypatch, capsys):
    from fusionloc import cli
    from fusionloc.datasets.importers.geotag import drive_as_photos

    photos = tmp_path / "photos"
    drive_as_photos(small_drive, photos, frames=4, reference_tum=tmp_path / "truth.tum", heading_sigma_deg=5.0)
    res = import_photos(photos, small_drive / "models" / "lod2.gml", tmp_path / "walk",
                        reference=tmp_path / "truth.tum")
    assert res.frames == 4
    drive = load_drive(tmp_path / "walk")
    assert (drive.camera.width, drive.camera.height) == (320, 256) and drive.meta["platform"] == "handheld"
    # the photos' GNSS is the simulated camera's true position: imported back to the centimetre, on the same clock
    from fusionloc.datasets.tum import read_tum

    sim = load_drive(small_drive)
    cams = read_tum(small_drive / sim.meta["camera_reference"], name="camera")
    truth = np.array([cams.positions[np.argmin(np.abs(cams.t - f.t))] for f in sim.frames[:4]]) + sim.origin
    got = np.array([g.position for g in drive.gnss]) + drive.origin
    assert np.abs(got - truth).max() < 0.01
    assert np.allclose([f.t for f in drive.frames], [f.t - sim.frames[0].t for f in sim.frames[:4]], atol=1e-3)
    # the reference: camera poses given in UTC and absolute CRS coordinates -> body poses on the drive's clock
    ref_cam = drive.reference.poses @ drive.T_body_cam
    assert np.abs(ref_cam[:, :3, 3] + drive.origin - truth).max() < 1e-6
    assert np.allclose(drive.reference.t, [f.t for f in drive.frames], atol=1e-6)
    monkeypatch.setattr(sys, "argv", ["fusionloc", "run", str(tmp_path / "walk"), "--out", str(tmp_path / "runs"),
                                      "--no-progress", "--lod", "2"])
    try:
        cli.main()
    except SystemExit as ex:
        assert ex.code in (0, None), capsys.readouterr().err
    metrics = list((tmp_path / "runs").glob("*/metrics.json"))
    assert metrics and (metrics[0].parent / "report.html").is_file()
    summary = json.loads((metrics[0].parent / "summary.json").read_text())
    assert summary["lod2"]["compass_headings"] == 4  # every photo's GPSImgDirection went to the fusion
    assert json.loads(metrics[0].read_text())["lod2"]  # with a reference the run scores its estimators


def test_the_photos_compass_comes_back_as_the_cameras_grid_heading(small_drive, tmp_path):
    """GPSImgDirection is written from true north (drive_as_photos turns the camera's grid heading by the
    meridian convergence) and read back as a heading from the drive's grid north; a photo without one is NaN."""
    from fusionloc.datasets.compass import compass_headings
    from fusionloc.datasets.importers.geotag import drive_as_photos
    from fusionloc.datasets.tum import read_tum

    photos = tmp_path / "photos"
    drive_as_photos(small_drive, photos, frames=3, heading_sigma_deg=0.0)
    drive_as_photos(small_drive, tmp_path / "plain", frames=4)  # the fourth photo carries no heading
    (tmp_path / "plain" / "IMG_0003.jpg").rename(photos / "IMG_0003.jpg")
    import_photos(photos, small_drive / "models" / "lod2.gml", tmp_path / "walk")
    drive = load_drive(tmp_path / "walk")
    got = compass_headings(drive, drive.frames)
    sim = load_drive(small_drive)
    cams = read_tum(small_drive / sim.meta["camera_reference"], name="camera")
    axis = np.array([cams.poses[np.argmin(np.abs(cams.t - f.t))][:3, 2] for f in sim.frames[:3]])
    want = np.degrees(np.arctan2(axis[:, 0], axis[:, 1]))
    assert np.abs((got[:3] - want + 180) % 360 - 180).max() < 0.02, (got, want)
    assert np.isnan(got[3])


def test_a_compass_run_searches_the_headings_around_each_photos_compass(small_drive, tmp_path, monkeypatch):
    """`run --platform handheld --prior-attitude compass`: the frontend is handed the starts around each photo's
    GPSImgDirection (3 of 8 with the default 15 deg), the compass heading among them. The frontend itself is
    replaced by a recorder here: what is checked is what the run hands it."""
    import fusionloc.frontend
    from fusionloc.config import load_config
    from fusionloc.datasets.compass import compass_headings
    from fusionloc.datasets.importers.geotag import drive_as_photos
    from fusionloc.frame_loop import camera_heading_deg
    from fusionloc.pipeline import frame_loop
    from fusionloc.types import FrameRecord, Reason

    drive_as_photos(small_drive, tmp_path / "photos", frames=2, heading_sigma_deg=0.0)
    import_photos(tmp_path / "photos", small_drive / "models" / "lod2.gml", tmp_path / "walk")
    drive = load_drive(tmp_path / "walk")
    handed: list[tuple[float, float]] = []

    def recorder(image, mask, vc, camera, T_prior_cam, *, t, lod, method, **kw):
        handed.append((t, camera_heading_deg(T_prior_cam)))
        return None, FrameRecord(t=t, lod=lod, method=method, reason="recorded", reason_code=Reason.MATCHER_FAILED)

    monkeypatch.setattr(fusionloc.frontend, "localize_frame", recorder)
    cfg = load_config(None, {"drive": {"path": str(tmp_path / "walk")},
                             "run": {"platform": "handheld", "prior_attitude": "compass", "lods": [2]}})
    frame_loop(drive, drive.frames, drive.gnss, 2, cfg, progress=False)
    compass = compass_headings(drive, drive.frames)
    for fr, north_cw in zip(drive.frames, compass):
        got = np.array([90.0 - h for tt, h in handed if tt == fr.t])  # counter-clockwise from east -> compass
        turns = np.sort((got - north_cw + 180.0) % 360.0 - 180.0)
        assert np.allclose(turns, [-45.0, 0.0, 45.0], atol=1e-6), (got, north_cw)


def test_a_magnetic_or_unreadable_compass_is_counted_or_left_out(small_drive, tmp_path):
    """A magnetic heading (GPSImgDirectionRef M) is taken as true and counted; a heading that is not a number
    is no heading (NaN), never an error."""
    from dataclasses import replace

    from fusionloc import counted
    from fusionloc.datasets.compass import compass_headings
    from fusionloc.datasets.importers.geotag import drive_as_photos

    drive_as_photos(small_drive, tmp_path / "photos", frames=3, heading_sigma_deg=0.0)
    import_photos(tmp_path / "photos", small_drive / "models" / "lod2.gml", tmp_path / "walk")
    drive = load_drive(tmp_path / "walk")
    true_north = compass_headings(drive, drive.frames)
    photos = [dict(p) for p in drive.meta["photos"]]
    photos[0]["heading_ref"], photos[1]["heading_deg"], photos[2]["heading_deg"] = "M", "north-ish", None
    before = counted.COUNTS["compass heading magnetic"]
    got = compass_headings(replace(drive, meta=dict(drive.meta, photos=photos)), drive.frames)
    assert got[0] == pytest.approx(true_north[0]) and np.isnan(got[1]) and np.isnan(got[2])
    assert counted.COUNTS["compass heading magnetic"] == before + 1
