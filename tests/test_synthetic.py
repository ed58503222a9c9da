"""The synthetic world: model files round-trip through the readers, images behave like photos for ORB/Canny,
GNSS errors follow the configured model, drives are deterministic and consistent (mask vs model vs poses)."""

from __future__ import annotations

import hashlib
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pytest

from fusionloc.citymodel import load_city_model
from fusionloc.citymodel.writers import write_citygml, write_cityjson
from fusionloc.datasets.drive import load_drive
from fusionloc.datasets.synthetic import default_camera, simulate_drive
from fusionloc.datasets.synthetic.city import PRESETS, generate_city
from fusionloc.datasets.synthetic.facades import lod2, lod3
from fusionloc.datasets.synthetic.geom import buildings_to_mesh
from fusionloc.datasets.synthetic.gnss import (
    GnssErrorModel,
    degrade_reference_gnss,
    hidden_sky_fraction,
    simulate_errors,
)
from fusionloc.render import VirtualCamera
from fusionloc.types import SurfaceClass as SC


@pytest.fixture(scope="module")
def city():
    return generate_city(seed=3, preset="canyon", length=200.0, s_max=110.0)


@pytest.fixture(scope="module")
def drive_dir(tmp_path_factory) -> Path:
    return simulate_drive(tmp_path_factory.mktemp("drive") / "canyon", frames=10, seed=1, width=320, height=256)


def _openings_per_building(mesh):
    out = Counter()
    for cls in (SC.WINDOW, SC.DOOR):
        sel = mesh.tri_class == cls
        for b, _s in set(zip(mesh.tri_building[sel].tolist(), mesh.tri_surface[sel].tolist())):
            out[(mesh.building_ids[b], int(cls))] += 1
    return out


def _sorted_triangles(mesh):
    tv = np.round(mesh.triangle_vertices(), 2)
    key = np.sort(tv.reshape(len(tv), 9), axis=1)
    return key[np.lexsort(key.T[::-1])]


@pytest.mark.parametrize("lod", [2, 3])
def test_citygml_and_cityjson_read_back_identically(tmp_path, city, lod):
    buildings = lod2(city) if lod == 2 else lod3(city)
    gml = write_citygml(tmp_path / "m.gml", buildings, crs=city.crs, origin=city.origin)
    cj = write_cityjson(tmp_path / "m.city.json", buildings, crs=city.crs, origin=city.origin)
    text = gml.read_text()
    assert 'srsName="urn:ogc:def:crs:EPSG::25832"' in text
    a = load_city_model(gml, origin=city.origin)
    b = load_city_model(cj, origin=city.origin)
    ours = buildings_to_mesh(buildings)
    assert a.crs == b.crs == "EPSG:25832"
    # both files give the same triangles; our own mesh (same corners, earcut on unrounded local coordinates
    # may merge collinear points differently) covers the same area per class
    assert a.n_triangles == b.n_triangles
    assert Counter(a.tri_class.tolist()) == Counter(b.tri_class.tolist())
    for c in np.unique(ours.tri_class):
        assert a.triangle_areas()[a.tri_class == c].sum() == pytest.approx(
            ours.triangle_areas()[ours.tri_class == c].sum(), rel=1e-4)
    assert sorted(a.building_ids) == sorted(b.building_ids) == sorted(x.id for x in buildings)
    np.testing.assert_allclose(_sorted_triangles(a), _sorted_triangles(b), atol=0.011)
    np.testing.assert_allclose(a.triangle_areas().sum(), ours.triangle_areas().sum(), rtol=1e-5)
    expected = Counter()
    for bg in buildings:
        for s in bg.surfaces:
            for o in s.openings:
                expected[(bg.id, int(o.cls))] += 1
    assert _openings_per_building(a) == _openings_per_building(b) == expected
    if lod == 3:
        assert "<bldg:opening>" in text and "<gml:interior>" in text and "<bldg:Window " in text
        assert expected and sum(v for (_, c), v in expected.items() if c == SC.DOOR) > 0
        assert (a.tri_class == SC.INSTALLATION).any()
    else:
        assert not expected and "<gml:interior>" not in text


def test_lod3_has_holes_reveals_and_underpasses_the_lod2_lacks(city):
    m2, m3 = buildings_to_mesh(lod2(city)), buildings_to_mesh(lod3(city))
    wall2 = m2.triangle_areas()[m2.tri_class == SC.WALL].sum()
    win3 = m3.triangle_areas()[np.isin(m3.tri_class, [SC.WINDOW, SC.DOOR])].sum()
    assert win3 > 0.05 * wall2  # a real window grid
    # windows are set back from the wall plane by the reveal (0.1-0.3 m): the window surface lies behind the
    # LoD2 wall, so a ray through a window centre travels further in LoD3 than in LoD2
    g3 = lod3(city)
    spec_by_id = {b.id: b for b in city.buildings}
    vc2, vc3 = VirtualCamera(m2), VirtualCamera(m3)
    checked = 0
    for bg in g3[:6]:
        wall = bg.surfaces[0]
        for o in wall.openings[:3]:
            ring = o.polygons[0].outer
            c = ring.mean(axis=0)
            n = np.cross(ring[1] - ring[0], ring[2] - ring[0])
            n /= np.linalg.norm(n)
            origin = c + 3.0 * n
            d2 = vc2.cast(origin[None], -n[None])["t_hit"][0]
            d3 = vc3.cast(origin[None], -n[None])["t_hit"][0]
            reveal = spec_by_id[bg.id].reveal
            assert d3 - d2 == pytest.approx(reveal, abs=0.01)
            checked += 1
    assert checked >= 6
    # underpass: open in LoD3, solid in LoD2 (the paper's failure case)
    spec = generate_city(seed=5, preset="canyon", length=600.0, s_max=500.0)
    b = next(b for b in spec.buildings if b.underpass)
    u = (b.underpass[0] + b.underpass[1]) / 2
    p = np.array([*(b.c0 + u * b.e - 2.0 * b.d), b.base_z + 1.5])
    d = np.array([*b.d, 0.0])
    g2 = [bb for bb in lod2(spec) if bb.id == b.id]
    g3 = [bb for bb in lod3(spec) if bb.id == b.id]
    assert np.isfinite(VirtualCamera(buildings_to_mesh(g2)).cast(p[None], d[None])["t_hit"][0])
    assert not np.isfinite(VirtualCamera(buildings_to_mesh(g3)).cast(p[None], d[None])["t_hit"][0])


def test_a_start_heading_turns_the_whole_city_about_the_origin():
    """heading_deg gives the same city turned: every building's footprint is the heading-0 one rotated, its
    heights unchanged, and the route starts in that direction."""
    east = generate_city(seed=3, preset="canyon", length=200.0, s_max=110.0)
    turned = generate_city(seed=3, preset="canyon", length=200.0, s_max=110.0, heading_deg=60.0)
    a = np.deg2rad(60.0)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    assert turned.route.heading[0] == pytest.approx(a)
    assert np.allclose(turned.route.xy, east.route.xy @ R.T, atol=1e-9)
    assert len(turned.buildings) == len(east.buildings) > 10
    for b0, b1 in zip(east.buildings, turned.buildings):
        assert np.allclose(b1.corners(), b0.corners() @ R.T, atol=1e-6)
        assert b1.height == b0.height and b1.roof == b0.roof


def test_presets_differ_as_documented():
    assert set(PRESETS) >= {"canyon", "one_side", "lod2_blocks", "square"}
    one = generate_city(seed=0, preset="one_side", length=200.0)
    assert all(b.lod3 == (b.side > 0) for b in one.buildings)
    blocks = generate_city(seed=0, preset="lod2_blocks", length=200.0)
    assert not any(b.lod3 for b in blocks.buildings)
    assert all(g.lod == 2 for g in lod3(blocks))
    canyon = generate_city(seed=0, preset="canyon", length=200.0)
    square = generate_city(seed=0, preset="square", length=200.0)
    assert len(square.buildings) < 0.6 * len(canyon.buildings)
    roofs = Counter(b.roof for b in generate_city(seed=0, preset="canyon", length=600.0).buildings)
    assert set(roofs) == {"flat", "gabled", "hipped"}


@pytest.mark.slow
def test_same_seed_identical_files_different_seed_different_city(tmp_path):
    kw = dict(frames=3, width=96, height=80)
    a = simulate_drive(tmp_path / "a", seed=4, **kw)
    b = simulate_drive(tmp_path / "b", seed=4, workers=2, **kw)  # two rendering processes: the same files
    c = simulate_drive(tmp_path / "c", seed=5, **kw)

    def digests(root):
        return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
                for p in sorted(root.rglob("*")) if p.is_file()}

    da, db, dc = digests(a), digests(b), digests(c)
    assert len(da) >= 12 and da == db
    assert dc["models/lod2.gml"] != da["models/lod2.gml"]
    sa, sc_ = generate_city(4, length=150.0), generate_city(5, length=150.0)
    assert not np.allclose(sa.route.xy[-1], sc_.route.xy[-1]) or \
        [round(x.length, 3) for x in sa.buildings] != [round(x.length, 3) for x in sc_.buildings]


def test_small_drive_is_consistent(drive_dir):
    drive = load_drive(drive_dir)
    assert len(drive.frames) == 10 and drive.models.keys() == {2, 3}
    assert drive.camera.width == 320 and drive.camera.fx == pytest.approx(256.0)
    img = cv2.imread(str(drive.frames[0].image))
    assert img.shape == (256, 320, 3)
    # camera mounted looking forward and 7 deg down (within the 0.4 deg misalignment)
    z_cam_in_body = drive.T_body_cam[:3, 2]
    assert np.degrees(np.arcsin(-z_cam_in_body[2])) == pytest.approx(7.0, abs=1.5)
    assert z_cam_in_body[0] > 0.99
    # GNSS at 5 Hz over the 4.5 s (minus outages), near the antenna
    assert 10 <= len(drive.gnss) <= 23
    ref = drive.reference
    assert ref.t[0] <= drive.frames[0].t and ref.t[-1] >= drive.frames[-1].t
    # the mask's building pixels agree with the LoD3 model rendered at the true camera pose
    mesh = load_city_model(drive.models[3], origin=drive.origin)
    vc = VirtualCamera(mesh)
    k = int(np.searchsorted(ref.t, drive.frames[5].t))
    T_world_cam = ref.poses[k] @ drive.T_body_cam
    r = vc.render(drive.camera, T_world_cam)
    mask = cv2.imread(str(drive.frames[5].mask))[..., ::-1]
    mask_building = np.all(mask == (70, 70, 70), axis=2)
    model_building = r.hit
    inter = (mask_building & model_building).sum()
    union = (mask_building | model_building).sum()
    assert mask_building.mean() > 0.15
    assert inter / union > 0.8


def _street_image(width=616, height=514):
    from fusionloc.datasets.synthetic.images import PhotoRenderer
    from fusionloc.datasets.synthetic.world import build_true_world
    from fusionloc.geometry import look_at

    spec = generate_city(seed=2, preset="canyon", length=160.0, s_max=120.0)
    world = build_true_world(spec, seed=2, s_range=(0.0, 130.0))
    p, t, n = spec.route.frame(40.0)
    eye = np.array([*(p - 4.5 * n), 1.5])
    target = np.array([*(p + 25.0 * t + 11.0 * n), 6.0])  # a facade on the left, ahead
    cam = default_camera(width, height)
    img, mask, cls = PhotoRenderer(world.mesh, world.material, seed=2).render(cam, look_at(eye, target))
    return img, cls


def test_facade_image_gives_orb_keypoints_and_canny_window_outlines():
    img, cls = _street_image()
    gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    kps = cv2.ORB_create(nfeatures=5000).detect(gray, None)
    assert len(kps) >= 500
    edges = cv2.Canny(gray, 50, 150) > 0
    # window outlines: pixels where the true class changes between wall and window/frame
    win = np.isin(cls, [SC.WINDOW, SC.WINDOW_FRAME])
    wall = cls == SC.WALL
    outline = win & (cv2.dilate(wall.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0)
    assert outline.sum() > 500
    near_edge = cv2.dilate(edges.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    assert near_edge[outline].mean() > 0.6
    # and Canny is not simply everywhere
    assert edges.mean() < 0.25


def test_gnss_errors_match_the_configured_model():
    model = GnssErrorModel(rate_hz=1.0, outage_per_min=0.0)
    rng = np.random.default_rng(0)
    t = np.arange(0.0, 40000.0, 1.0)
    hidden = np.where((t // 2000) % 2 == 0, 0.15, 0.7)
    sim = simulate_errors(t, hidden, model, rng)
    err, out = sim["error"], sim["outlier"]
    h = np.linalg.norm(err[:, :2], axis=1)
    for level in (0.15, 0.7):
        sel = (hidden == level) & ~out
        rms = np.sqrt(np.mean(h[sel] ** 2))
        assert rms == pytest.approx(model.expected_horizontal_rms(np.array([level])), rel=0.10)
        rate = out[hidden == level].mean()
        assert abs(rate - model.nlos_prob(np.array([level]))[0]) < 0.02
    rms_lo = np.sqrt(np.mean(h[(hidden == 0.15) & ~out] ** 2))
    rms_hi = np.sqrt(np.mean(h[(hidden == 0.7) & ~out] ** 2))
    assert rms_hi > 2.5 * rms_lo
    assert np.percentile(h[out], 5) > 8.0 and np.median(h[out]) > 20.0  # outliers of tens of metres
    # slowly varying bias: neighbouring errors strongly correlated, 5 tau apart not
    e = np.where(out, 0.0, err[:, 0]) / model.sigma_mp(hidden)
    lag1 = np.corrcoef(e[:-1], e[1:])[0, 1]
    lag150 = np.corrcoef(e[:-150], e[150:])[0, 1]
    assert lag1 > 0.8 and abs(lag150) < 0.2
    # the reported sigma is sometimes too optimistic: far more 3-sigma exceedances than a Gaussian's 0.3 %
    z = np.abs(err[:, 0]) / sim["sigma"][:, 0]
    assert (z > 3).mean() > 0.03


def test_gnss_outages_and_degrade_reference(drive_dir):
    model = GnssErrorModel(rate_hz=10.0, outage_per_min=2.0)
    sim = simulate_errors(np.arange(0, 600, 0.1), np.full(6000, 0.3), model, np.random.default_rng(1))
    assert 0.5 < sim["valid"].mean() < 0.99
    # NLOS comes in episodes of about nlos_burst_s (2 s = 20 epochs at 10 Hz), not single epochs
    o = sim["outlier"].astype(int)
    starts = np.flatnonzero(np.diff(o) == 1)
    assert len(starts) >= 5 and o.sum() / len(starts) > 8
    drive = load_drive(drive_dir)
    fixes = degrade_reference_gnss(drive.reference, drive.lever_arm, sigma_m=5.0, seed=3)
    assert len(fixes) > 15 and all(f.position.shape == (3,) and (f.sigma > 0).all() for f in fixes)
    again = degrade_reference_gnss(drive.reference, drive.lever_arm, sigma_m=5.0, seed=3)
    assert all(np.array_equal(a.position, b.position) for a, b in zip(fixes, again))


def test_hidden_sky_larger_in_the_canyon_than_on_the_square():
    vals = {}
    for preset in ("canyon", "square"):
        spec = generate_city(seed=1, preset=preset, length=200.0, s_max=180.0)
        vc = VirtualCamera(buildings_to_mesh(lod2(spec)))
        p, t, n = spec.route.frame(np.arange(40.0, 140.0, 5.0))
        ant = np.column_stack([p - 4.5 * n, np.full(len(p), 1.75)])
        vals[preset] = hidden_sky_fraction(vc, ant).mean()
    assert vals["canyon"] > 0.3 and vals["square"] < 0.6 * vals["canyon"]


def test_simulate_command_lists_presets():
    from typer.testing import CliRunner

    from fusionloc.cli import app

    res = CliRunner().invoke(app, ["simulate", "--list"])
    assert res.exit_code == 0
    for name in PRESETS:
        assert name in res.output


def test_drive_plan_is_smooth_with_stops_curves_and_lane_changes():
    from fusionloc.datasets.synthetic.trajectory import plan_drive

    found = {"stop": False, "lane_change": False, "curve": False}
    for seed in range(4):
        spec = generate_city(seed=seed, preset="canyon", length=1400.0, s_max=0.0)
        plan = plan_drive(spec.route, spec.config, np.random.default_rng(seed), duration=100.0)
        v = plan.speed
        acc = np.gradient(v, plan.t)
        assert v.max() < 10.5 and v.min() >= -1e-9
        assert np.percentile(np.abs(acc), 99) < 2.5
        pos = plan.poses[:, :3, 3]
        # body x axis along the velocity (where moving)
        vel = np.gradient(pos, plan.t, axis=0)
        moving = v > 1.0
        fwd = plan.poses[moving, :3, 0]
        cosang = np.einsum("ij,ij->i", fwd[:, :2], vel[moving, :2]) / np.linalg.norm(vel[moving, :2], axis=1)
        assert cosang.min() > np.cos(np.deg2rad(3.0))
        # pitch and roll stay small, rotations orthonormal
        assert np.abs(plan.poses[:, 2, 0]).max() < 0.03 and np.abs(plan.poses[:, 2, 1]).max() < 0.03
        R = plan.poses[:, :3, :3]
        assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-9)
        found["stop"] |= any(b - a >= 3.0 for a, b in plan.stops) and (v < 0.05).any()
        p, t, n = spec.route.frame(plan.s)
        lateral = np.einsum("ij,ij->i", pos[:, :2] - p, n)
        found["lane_change"] |= lateral.max() - lateral.min() > 2.5
        found["curve"] |= np.abs(np.interp(plan.s, spec.route.s, spec.route.curvature)).max() > 1 / 150
    assert all(found.values()), found


def test_distorted_camera_images_match_the_model(tmp_path):
    dist = (-0.12, 0.03, 0.0, 0.0, 0.0)
    root = simulate_drive(tmp_path / "d", frames=2, seed=2, width=200, height=160, distortion=dist)
    drive = load_drive(root)
    assert drive.camera.dist == dist
    vc = VirtualCamera(load_city_model(drive.models[2], origin=drive.origin))
    k = int(np.searchsorted(drive.reference.t, drive.frames[1].t))
    r = vc.render(drive.camera, drive.reference.poses[k] @ drive.T_body_cam)
    mask = np.all(cv2.imread(str(drive.frames[1].mask))[..., ::-1] == (70, 70, 70), axis=2)
    assert (mask & r.hit).sum() / (mask | r.hit).sum() > 0.8


@pytest.mark.slow
def test_simulate_command_writes_a_drive_and_rejects_unknown_presets(tmp_path):
    import subprocess
    import sys

    out = tmp_path / "cli"
    res = subprocess.run([sys.executable, "-m", "fusionloc", "simulate", "--preset", "square", "--frames", "3",
                          "--width", "64", "--height", "48", "--seed", "2", "--out", str(out)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "GNSS:" in res.stdout and (out / "manifest.json").is_file()
    assert len(load_drive(out).frames) == 3
    bad = subprocess.run([sys.executable, "-m", "fusionloc", "simulate", "--preset", "nowhere", "--out",
                          str(tmp_path / "bad")], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2
    assert bad.stderr.strip().count("\n") == 0 and "unknown preset 'nowhere'" in bad.stderr


def test_true_world_walls_deviate_from_the_model_by_decimetres(city):
    """Rays from the street hit the true facades a few centimetres to decimetres off the LoD3 model's walls."""
    from fusionloc.datasets.synthetic.world import build_true_world

    world = build_true_world(city, seed=3, s_range=(0.0, 120.0))
    walls_true = world.buildings_mesh.select(world.buildings_mesh.tri_class == SC.WALL)
    m3 = buildings_to_mesh(lod3(city))
    vt, vm = VirtualCamera(walls_true), VirtualCamera(m3.select(m3.tri_class == SC.WALL))
    s = np.arange(10.0, 100.0, 0.7)
    p, t, n = city.route.frame(s)
    devs = []
    for side in (1, -1):
        o = np.column_stack([p, np.full(len(s), 2.0 + 1.3 * (np.arange(len(s)) % 7))])  # heights 2-10 m
        d = np.column_stack([side * n, np.zeros(len(s))])
        a, b = vt.cast(o, d)["t_hit"], vm.cast(o, d)["t_hit"]
        ok = np.isfinite(a) & np.isfinite(b)
        dev = np.abs(a[ok] - b[ok])
        devs.append(dev[dev < 1.0])  # the same wall in both (not a gap seen in one only)
    devs = np.concatenate(devs)
    assert len(devs) > 100
    assert 0.02 < np.median(devs) < 0.3 and np.percentile(devs, 95) < 0.45
