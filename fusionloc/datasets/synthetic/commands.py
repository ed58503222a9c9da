"""``fusionloc simulate``: write a synthetic drive folder (city models, images, masks, GNSS, reference)."""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    @app.command()
    def simulate(
        preset: str = typer.Option("canyon", help="City preset (see --list)."),
        frames: int = typer.Option(60, help="Number of camera frames."),
        seed: int = typer.Option(0, help="Seed of city, drive, images and GNSS."),
        out: Path | None = typer.Option(None, help="Drive folder to write (default drives/<preset>-seed<S>)."),
        width: int = typer.Option(616, help="Image width in pixels."),
        height: int = typer.Option(514, help="Image height in pixels."),
        rate: float = typer.Option(2.0, help="Camera rate in Hz."),
        gnss_rate: float = typer.Option(5.0, help="GNSS rate in Hz."),
        mount: str = typer.Option("forward", help="Camera mount: forward (looking ahead, 7 deg down) or side."),
        workers: int = typer.Option(0, help="Processes rendering frames (0 = auto)."),
        image_format: str = typer.Option("png", "--image-format", help="png (lossless) or jpg (smaller, faster)."),
        heading_deg: float = typer.Option(0.0, "--heading-deg", help="The route's direction at the start, degrees "
                                          "from east counter-clockwise."),
        list_presets: bool = typer.Option(False, "--list", help="List the presets and exit."),
    ):
        """Simulate a drive through a synthetic city.

        Example: fusionloc simulate --preset canyon --frames 60 --seed 0 --out drives/canyon
        """
        from fusionloc.datasets.synthetic import PRESETS, simulate_drive
        from fusionloc.errors import ConfigError

        if list_presets:
            for name, cfg in PRESETS.items():
                typer.echo(f"{name:<12} {cfg.description}")
            return
        if mount not in ("forward", "side"):
            raise ConfigError(f"--mount must be 'forward' or 'side', not '{mount}'")
        out = out or Path("drives") / f"{preset}-seed{seed}"
        path = simulate_drive(out, preset=preset, frames=frames, seed=seed, width=width, height=height,
                              rate_hz=rate, mount=mount, gnss_rate_hz=gnss_rate, progress=True,
                              workers=workers, image_format=image_format, heading_deg=heading_deg)
        typer.echo(summary(path))
        typer.echo(f"drive written to {path}")


def summary(path: Path) -> str:
    """A few lines on a simulated drive: city, route, GNSS errors against the truth."""
    import json

    import numpy as np

    man = json.loads((path / "manifest.json").read_text())
    meta = man.get("meta", {})
    a = np.loadtxt(path / meta.get("gnss_truth", "gnss_truth.csv"), delimiter=",", skiprows=1, ndmin=2)
    out, valid = a[:, 4] > 0, a[:, 5] > 0
    h = np.hypot(a[:, 1], a[:, 2])
    inl = valid & ~out
    rms = float(np.sqrt(np.mean(h[inl] ** 2))) if inl.any() else float("nan")
    return (f"{man['name']}: {meta.get('n_buildings')} buildings, route {meta.get('route_length_m', 0):.0f} m, "
            f"{len(meta.get('stops', []))} stops\n"
            f"GNSS: {int(valid.sum())} fixes of {len(a)} epochs, horizontal RMS {rms:.2f} m without outliers, "
            f"{100 * out[valid].mean():.1f} % outliers, sky hidden {100 * a[:, 6].mean():.0f} % on average")
