"""Shared fixtures: the real data folder (../shared or $FUSIONLOC_SHARED), skipped cleanly when absent.

Every test that takes the ``shared`` fixture (directly or through ``citymodels`` / ``route3``) is marked
``shared``, so ``-m "not shared"`` leaves them out; tests over a few seconds carry ``@pytest.mark.slow``.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def shared_dir() -> Path | None:
    env = os.environ.get("FUSIONLOC_SHARED")
    p = Path(env) if env else ROOT.parent / "shared"
    return p if (p / "data").is_dir() else None


def pytest_collection_modifyitems(config, items):
    for item in items:
        if "shared" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.shared)


@pytest.fixture(scope="session")
def shared() -> Path:
    p = shared_dir()
    if p is None:
        pytest.skip("real data not found: put the shared folder at ../shared or set FUSIONLOC_SHARED")
    return p


@pytest.fixture(scope="session")
def citymodels(shared) -> Path:
    return shared / "data" / "citymodels"


@pytest.fixture(scope="session")
def route3(shared) -> Path:
    return shared / "data" / "route3-munich"


@pytest.fixture(scope="session")
def small_drive(tmp_path_factory) -> Path:
    """A small synthetic canyon drive (10 frames, 320x256, seed 1), simulated once per test session."""
    from fusionloc.datasets.synthetic import simulate_drive

    out = tmp_path_factory.mktemp("drives") / "canyon_small"
    simulate_drive(out, preset="canyon", frames=10, seed=1, width=320, height=256, rate_hz=2.0)
    return out
