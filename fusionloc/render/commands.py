"""``fusionloc render FILE --camera CAMERA.json --pose POSE --out DIR``: one virtual image of a city model.

Writes normal.png (the paper's |n| colouring), semantic.png (class colours), edges.png (class, depth and crease
boundaries), building_mask.png and render.npz (every per-pixel array, the camera and the pose).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import typer

from fusionloc.errors import InputError


def parse_pose(pose: str) -> np.ndarray:
    """T_world_cam (absolute project-CRS coordinates) from "x y z yaw pitch roll" or a file with a 4x4 matrix.

    Angles in degrees: yaw counter-clockwise from east (the viewing direction), pitch above the horizon
    (negative looks down), roll about the viewing direction (positive lowers the image's right side).
    A file holds 16 numbers (text, .npy or JSON nested list): T_world_cam, OpenCV camera (x right, y down,
    z forward), translation in the project CRS.
    """
    from fusionloc.geometry import R_BODY_CAM_FORWARD, body_pose_from_heading

    p = Path(pose)
    if p.is_file():
        try:
            if p.suffix == ".npy":
                T = np.load(p)
            elif p.suffix == ".json":
                T = np.asarray(json.loads(p.read_text()), float)
            else:
                T = np.loadtxt(p, delimiter=None, ndmin=1)
        except (OSError, ValueError) as e:
            raise InputError(p, f"cannot read a 4x4 pose ({e})") from None
        T = np.asarray(T, float)
        if T.size != 16:
            raise InputError(p, f"a pose file needs 16 numbers (4x4 T_world_cam), found {T.size}")
        T = T.reshape(4, 4)
        R = T[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0 or not np.allclose(
                T[3], [0, 0, 0, 1]):
            raise InputError(p, "the pose is not a rigid transform (rotation not orthonormal or last row not 0 0 0 1)")
        return T
    try:
        v = [float(x) for x in pose.replace(",", " ").split()]
    except ValueError:
        v = []
    if len(v) != 6:
        raise InputError("--pose", f"expected 'x y z yaw pitch roll' (degrees) or a 4x4 matrix file, got {pose!r}")
    x, y, z, yaw, pitch, roll = v
    T_world_view = body_pose_from_heading(np.array([x, y, z]), np.radians(yaw), -np.radians(pitch), np.radians(roll))
    T = T_world_view.copy()
    T[:3, :3] = T_world_view[:3, :3] @ R_BODY_CAM_FORWARD
    return T


def _save_png(path: Path, img: np.ndarray) -> None:
    from PIL import Image

    Image.fromarray(np.ascontiguousarray(img)).save(path)


def _overlay(image_path: Path, edges: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The real image with the rendered building area tinted and the model edges in cyan (to check a pose)."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(image_path) as im:
            img = np.asarray(im.convert("RGB").resize((edges.shape[1], edges.shape[0]), Image.BILINEAR)).copy()
    except (OSError, UnidentifiedImageError) as e:
        raise InputError(image_path, f"cannot read the overlay image ({e})") from None
    img[mask] = (0.6 * img[mask] + [0, 0, 0.4 * 255]).astype(np.uint8)
    img[edges] = (0, 255, 255)
    return img


def render_command(
    file: Path = typer.Argument(..., help="City model (CityGML, CityJSON, OBJ, PLY)."),
    camera: Path = typer.Option(..., "--camera", help="camera.json (width, height, fx, fy, cx, cy, dist)."),
    pose: str = typer.Option(..., "--pose", help="'x y z yaw pitch roll' (project CRS, degrees) or a 4x4 file."),
    out: Path = typer.Option(Path("render"), "--out", help="Output folder."),
    lod: int | None = typer.Option(None, "--lod", min=0, max=3, help="LoD to render (default: highest)."),
    scale: float = typer.Option(1.0, "--scale", min=0.01, max=4.0, help="Render at this times the resolution."),
    source_crs: str | None = typer.Option(None, "--source-crs", help="CRS for files that name none."),
    project_crs: str | None = typer.Option(None, "--crs", help="Project CRS of the pose (default: the file's)."),
    overlay: Path | None = typer.Option(None, "--overlay", help="A real image to draw the model edges on "
                                           "(overlay.png; resized to the camera)."),
) -> None:
    """Ray-cast one virtual image: normal, semantic and edge PNGs and the per-pixel arrays (render.npz).

    Example: fusionloc render city.gml --camera drives/walk/camera.json --pose "691000 5336000 520 90 5 0" --out r
    """
    from fusionloc.citymodel import check_given_crs, load_city_model
    from fusionloc.datasets.drive import camera_from_json
    from fusionloc.render import VirtualCamera, building_mask, edge_image, normal_image, semantic_image

    try:
        cam_json = json.loads(Path(camera).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise InputError(camera, f"cannot read the camera ({e})") from None
    if not isinstance(cam_json, dict):
        raise InputError(camera, "the camera file must hold one JSON object")
    cam, _, _ = camera_from_json(cam_json, Path(camera))
    if scale != 1.0:
        cam = cam.scaled(scale)
    T_abs = parse_pose(pose)
    check_given_crs(source_crs, project_crs)  # the ray caster works in metres
    mesh = load_city_model(file, lod, source_crs=source_crs, project_crs=project_crs)
    T = T_abs.copy()
    T[:3, 3] -= mesh.origin
    r = VirtualCamera(mesh).render(cam, T)
    if not r.hit.any():  # blank images help no one: most often the pose is in another CRS than the model
        lo, hi = mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
        gap = float(np.linalg.norm(np.maximum(0.0, np.maximum(lo - T[:3, 3], T[:3, 3] - hi))))
        where = " ".join(f"{x:.1f}" for x in T_abs[:3, 3])
        box = " ".join(f"{x:.0f}" for x in lo + mesh.origin) + " .. " + " ".join(f"{x:.0f}" for x in hi + mesh.origin)
        raise InputError("--pose", f"no pixel sees the model: the camera at {where} is {gap:.0f} m from the model's "
                                   f"bounding box ({box}, {mesh.crs or 'its own coordinates'}); check the pose's CRS "
                                   f"(--crs) and its yaw and pitch")
    out.mkdir(parents=True, exist_ok=True)
    _save_png(out / "normal.png", normal_image(r))
    _save_png(out / "semantic.png", semantic_image(r))
    _save_png(out / "edges.png", edge_image(r).astype(np.uint8) * 255)
    _save_png(out / "building_mask.png", building_mask(r).astype(np.uint8) * 255)
    np.savez_compressed(out / "render.npz", hit=r.hit, t_hit=r.t_hit, depth=r.depth, xyz=r.xyz, normal=r.normal,
                        triangle_id=r.triangle_id, building=r.building, surface_class=r.surface_class, K=cam.K,
                        dist=cam.dist_array, T_world_cam=T, T_world_cam_abs=T_abs, origin=mesh.origin,
                        crs=np.array(mesh.crs or ""))
    if overlay is not None:
        _save_png(out / "overlay.png", _overlay(overlay, edge_image(r), building_mask(r)))
    seen = np.unique(r.building[r.hit & (r.building >= 0)])
    typer.echo(f"{cam.width}x{cam.height}: {100 * r.hit.mean():.1f}% of pixels on the model, {len(seen)} buildings "
               f"-> {out}/normal.png, semantic.png, edges.png, building_mask.png, render.npz "
               "(xyz in the local frame: add 'origin')")


def register(app: typer.Typer) -> None:
    app.command("render")(render_command)
