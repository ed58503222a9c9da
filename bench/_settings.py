"""``--set SECTION.KEY=VALUE`` for the benches: any setting of the run's config (e.g.
``matching.refine_vegetation_on_wall=true``, ``run.honest_aligned_cov=true``,
``matching.model_edges.probe_secant_floor=true``), the value in TOML syntax (a bare word is a string), checked against
the config's types by ``fusionloc.config.load_config``, so a typo stops the bench before it measures anything."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import tomllib

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from fusionloc.config import FusionlocConfig, _merge, load_config  # noqa: E402
from fusionloc.errors import ConfigError  # noqa: E402

SET_HELP = ("a config setting SECTION.KEY=VALUE (VALUE in TOML: true, 0.5, [3, 2], \"text\" or a bare word), "
            "repeatable; e.g. --set matching.refine_vegetation_on_wall=true")


def add_set_option(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--set", dest="settings", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help=SET_HELP)


def settings_overrides(items: list[str]) -> dict:
    """The nested overrides of ``--set`` items, later items winning; ConfigError for a malformed item."""
    out: dict = {}
    for item in items:
        key, eq, text = item.partition("=")
        parts = key.strip().split(".")
        if not eq or len(parts) < 2 or not all(parts):
            raise ConfigError(f"--set {item!r}: expected SECTION.KEY=VALUE, "
                              f"e.g. matching.refine_vegetation_on_wall=true")
        try:
            value = tomllib.loads(f"v = {text.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = text.strip()  # a bare word: the config's type decides whether a string fits
        for part in reversed(parts):
            value = {part: value}
        out = _merge(out, value)
    return out


def bench_config(items: list[str], base: dict | None = None) -> FusionlocConfig:
    """The run config of the defaults, ``base`` (a nested dict) and then the ``--set`` items."""
    return load_config(None, _merge(base or {}, settings_overrides(items)))
