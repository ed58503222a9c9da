"""The benches' ``--set SECTION.KEY=VALUE``: every section of the run's config reaches the bench, typed and
checked, and a mistake is one line before anything is measured."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

from _settings import bench_config, settings_overrides  # noqa: E402

from fusionloc.errors import ConfigError  # noqa: E402


def test_the_opt_ins_the_docs_name_reach_the_config():
    cfg = bench_config(["matching.refine_vegetation_on_wall=true", "run.honest_aligned_cov=true",
                        "matching.refine_open_sky_band_share=0.5", "fusion.isam2.solver=compiled",
                        "run.lods=[3]"],
                       {"matching": {"model_edges": {"probe_secant_floor": True}}})
    assert cfg.matching.refine_vegetation_on_wall is True
    assert cfg.run.honest_aligned_cov is True
    assert cfg.matching.refine_open_sky_band_share == 0.5
    assert cfg.fusion.isam2.solver == "compiled"
    assert cfg.run.lods == [3]
    assert cfg.matching.model_edges.probe_secant_floor is True  # --cfg's keys survive beside --set's


def test_later_items_win_and_siblings_merge():
    assert settings_overrides(["run.lods=[2]", "run.lods=[3]", "run.honest_aligned_cov=false"]) == \
        {"run": {"lods": [3], "honest_aligned_cov": False}}


@pytest.mark.parametrize("item,message", [
    ("matching.refine_vegetation_on_wall", "expected SECTION.KEY=VALUE"),
    ("honest_aligned_cov=true", "expected SECTION.KEY=VALUE"),
    ("matching.no_such_key=1", "unknown key 'matching.no_such_key'"),
    ("run.honest_aligned_cov=maybe", "run.honest_aligned_cov"),
])
def test_a_wrong_setting_is_a_config_error(item, message):
    with pytest.raises(ConfigError, match=message):
        bench_config([item])


def test_a_wrong_setting_stops_the_bench_in_one_line():
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "model_edges_seeds.py"), "--table-only",
                        "--set", "matching.no_such_key=1"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("model_edges_seeds.py: error: ") and "unknown key 'matching.no_such_key'" in last
