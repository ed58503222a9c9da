"""Usage errors end in the tool's one line on stderr and exit code 2, never in a traceback."""

from __future__ import annotations

import sys
from types import SimpleNamespace

import pytest

from fusionloc import cli


def _cli(capsys, monkeypatch, *args):
    """The installed entry point's behaviour in-process: exit code, stdout, stderr."""
    from fusionloc.counted import COUNTS

    COUNTS.clear()  # warnings other tests of this process counted are not this command's
    monkeypatch.setattr(sys, "argv", ["fusionloc", *args])
    with pytest.raises(SystemExit) as ex:
        cli.main()
    out = capsys.readouterr()
    return SimpleNamespace(returncode=ex.value.code, stdout=out.out, stderr=out.err)


@pytest.mark.parametrize("args,message", [
    (["no-such-thing"], "No such command 'no-such-thing'."),
    (["import", "photos", "/tmp", "--bogus"], "No such option: --bogus"),
    (["import", "photos", "/tmp", "--model", "m", "--out", "o", "--max-side", "-3"], "Invalid value for '--max-side'"),
    (["run"], "Missing argument"),
])
def test_usage_errors_are_one_line(args, message, capsys, monkeypatch):
    r = _cli(capsys, monkeypatch, *args)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fusionloc: error: ") and message in lines[0]
    assert "--help" in lines[0]


def test_a_group_without_its_command_shows_its_help(capsys, monkeypatch):
    r = _cli(capsys, monkeypatch, "import")
    assert "Traceback" not in r.stderr and "photos" in r.stdout and "rosbag" in r.stdout
