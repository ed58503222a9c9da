"""The configuration: defaults, presets, one-line errors, the dump round trip, the shipped config files."""

from __future__ import annotations

import subprocess
import sys

import pytest

from fusionloc.config import CONFIG_DIR, dump_config, load_config
from fusionloc.errors import ConfigError


def test_dump_round_trips(tmp_path):
    cfg = load_config()
    p = tmp_path / "dumped.toml"
    p.write_text(dump_config(cfg))
    assert load_config(p) == cfg


def test_unknown_key_names_the_key_and_the_allowed_ones(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[run]\nlodz = [2]\n")
    with pytest.raises(ConfigError) as e:
        load_config(p)
    msg = str(e.value)
    assert "\n" not in msg and "run.lodz" in msg and "lods" in msg and str(p) in msg


def test_bad_value_names_the_key(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[run]\nlods = [4]\nestimators = ['batch']\n")
    with pytest.raises(ConfigError, match=r"run\.lods"):
        load_config(p)
    p.write_text("[run]\nestimators = ['kalman']\n")
    with pytest.raises(ConfigError, match=r"run\.estimators.*allowed: gnss, ekf, isam2, batch"):
        load_config(p)


def test_preset_chain_applies_base_then_file(tmp_path):
    p = tmp_path / "mine.toml"
    p.write_text('preset = "demo"\n[simulate]\nframes = 7\n')
    cfg = load_config(p)
    demo = load_config(CONFIG_DIR / "demo.toml")
    assert cfg.simulate.frames == 7 and cfg.run.lods == demo.run.lods == [2, 3]


def test_invalid_toml_is_one_line(tmp_path):
    p = tmp_path / "broken.toml"
    p.write_text("[run\nlods = 2\n")
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_config(p)


@pytest.mark.parametrize("path", sorted(CONFIG_DIR.rglob("*.toml")), ids=lambda p: str(p.relative_to(CONFIG_DIR)))
def test_every_shipped_config_loads(path):
    load_config(path)


def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "fusionloc", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=120)


@pytest.mark.slow
def test_cli_config_dump_and_one_line_errors(tmp_path):
    r = _cli("config", "dump")
    assert r.returncode == 0 and "[run]" in r.stdout and "method = " in r.stdout
    bad = tmp_path / "bad.toml"
    bad.write_text("[fusion]\nnot_a_key = 1\n")
    r = _cli("run", str(bad))
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert "fusion.not_a_key" in r.stderr
    r = _cli("run", str(tmp_path / "missing"))
    assert r.returncode == 2 and "Traceback" not in r.stderr and "missing" in r.stderr


@pytest.mark.slow
def test_help_explains_every_command_with_an_example():
    r = _cli("--help")
    assert r.returncode == 0
    for cmd in ("demo", "run", "config"):
        assert cmd in r.stdout
    for cmd in ("demo", "run"):
        h = _cli(cmd, "--help")
        assert h.returncode == 0 and "Example" in h.stdout
