"""``fusionloc segment IMAGE... --out DIR``: the masks fusionloc computes for photos, as Cityscapes-palette PNGs.

For each IMAGE, DIR/<stem>_seg.png holds the classes in the Cityscapes palette (sky 70,130,180; building
70,70,70; road 128,64,128 for the ground; vegetation 107,142,35; car 0,0,142 for vehicles; pole 153,153,153 for
the rest), the format the pipeline reads as a drive's masks; ``--overlay`` adds <stem>_overlay.png (the photo
with the classes blended over it).  No city model is needed.
"""

from __future__ import annotations

from pathlib import Path

import typer

from fusionloc.errors import InputError


def read_rgb(path: Path):
    import cv2

    if not path.is_file():
        raise InputError(path, "image file not found")
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise InputError(path, "cannot read the image (not a PNG / JPEG / TIFF OpenCV can decode)")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".webp")


def expand_images(paths: list[Path]) -> list[Path]:
    """The images named, a folder standing for the images in it (sorted by name)."""
    out: list[Path] = []
    for p in paths:
        if p.is_dir():
            found = sorted(q for q in p.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES and q.is_file())
            if not found:
                raise InputError(p, f"a folder without images ({', '.join(IMAGE_SUFFIXES)})")
            out += found
        else:
            out.append(p)
    return out


def write_palette_png(path: Path, labels) -> None:
    """(H,W) class indices -> an RGB PNG in the Cityscapes palette."""
    import cv2

    from fusionloc.segmentation.labels import PALETTE

    if not cv2.imwrite(str(path), cv2.cvtColor(PALETTE[labels], cv2.COLOR_RGB2BGR)):
        raise InputError(path, "cannot write the mask PNG")


def segment_command(
    images: list[Path] = typer.Argument(..., help="Photos (PNG / JPEG) to segment, or folders of them."),
    out: Path = typer.Option(..., "--out", help="Folder for <stem>_seg.png (created)."),
    overlay: bool = typer.Option(False, "--overlay", help="Also write <stem>_overlay.png (classes over the photo)."),
    model: Path | None = typer.Option(None, "--model", help="A model file from `python -m "
                                      "fusionloc.segmentation.train` or `.train_cnn` instead of the shipped one."),
    network: str = typer.Option("per_pixel", "--network", help="The shipped network: per_pixel (street.onnx) or "
                                "cnn (street_cnn.onnx), as matching.shipped_network."),
):
    """Segment street photos into sky, building, ground, vegetation, vehicle and other (Cityscapes palette PNGs).

    Example: fusionloc segment drive/images/*.jpg --out masks --overlay
    """
    import logging

    import cv2
    import numpy as np
    from tqdm import tqdm

    from fusionloc.segmentation.labels import overlay as blend  # the name 'overlay' is the option
    from fusionloc.segmentation.street import SHIPPED_MODELS, segment_image

    log = logging.getLogger("fusionloc")
    if model is not None and not model.is_file():
        raise InputError(model, "segmentation model not found (a .onnx file of python -m "
                                "fusionloc.segmentation.train_cnn or .train)")
    if network not in SHIPPED_MODELS:
        raise InputError("--network", f"unknown shipped network {network!r} (allowed: {', '.join(SHIPPED_MODELS)})")
    model = model or SHIPPED_MODELS[network]
    images = expand_images(images)
    out.mkdir(parents=True, exist_ok=True)
    shares = []
    for path in tqdm(images, desc="segment", unit="image", disable=len(images) < 3):
        rgb = read_rgb(path)
        seg = segment_image(rgb, model=model)
        write_palette_png(out / f"{path.stem}_seg.png", seg.labels)
        if overlay:
            cv2.imwrite(str(out / f"{path.stem}_overlay.png"), cv2.cvtColor(blend(rgb, seg.labels),
                                                                            cv2.COLOR_RGB2BGR))
        shares.append((seg.sky.mean(), seg.building.mean()))
    s = np.asarray(shares)
    log.info("segmented %d images into %s: sky %.0f %%, building %.0f %% of the pixels on average", len(images),
             out, 100 * s[:, 0].mean(), 100 * s[:, 1].mean())


def register(app: typer.Typer) -> None:
    app.command("segment")(segment_command)
