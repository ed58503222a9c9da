"""``fusionloc simulate``: write a synthetic drive folder (city models, images, masks, GNSS, reference)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def register(app: typer.Typer) -> None:
    @app.command()
    def simulate(
        preset: str = typer.Option("canyon", help="City preset (see --list)."),
        frames: int = typer.Option(60, help="Number of camera frames."),
        seed: int = typer.Option(0, help="Seed of city, drive, images and GNSS."),
        out: Optional[Path] = typer.Option(None, help="Drive folder to write (default drives/<preset>-seed<S>)."),
        width: int = typer.Option(616, help="Image width in pixels."),
        height: int = typer.Option(514, help="Image height in pixels."),
        rate: float = typer.Option(2.0, help="Camera rate in Hz."),
        gnss_rate: float = typer.Option(5.0, help="GNSS rate in Hz."),
        mount: str = typer.Option("forward", help="Camera mount: forward (looking ahead, 7 deg down) or side."),
        workers: int = typer.Option(0, help="Processes rendering frames (0 = auto)."),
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
                              workers=workers)
        typer.echo(f"drive written to {path}")
