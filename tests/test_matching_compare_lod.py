"""fusionloc compare-lod: the paper's table over a small drive, and its JSON document."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

sys.path.insert(0, str(Path(__file__).parent))
from _scene import write_box_drive  # noqa: E402


@pytest.fixture(scope="module")
def box_drive(tmp_path_factory):
    return write_box_drive(tmp_path_factory.mktemp("box") / "drive", frames=2)


def _run(args):
    from fusionloc.cli import app

    return CliRunner().invoke(app, args, catch_exceptions=False)


@pytest.mark.slow
def test_compare_lod_json(box_drive, tmp_path):
    out = tmp_path / "cmp.json"
    r = _run(["compare-lod", str(box_drive), "--methods", "sobel,mask_canny", "--json", str(out),
              "--max-frames", "2", "--offset-m", "1", "--offset-deg", "1", "--no-progress"])
    assert r.exit_code == 0, r.output
    assert "sobel" in r.output and "mask_canny" in r.output and "gain" in r.output
    doc = json.loads(out.read_text())
    assert set(doc["methods"]) == {"sobel", "mask_canny"}
    for _m, d in doc["methods"].items():
        assert set(d) == {"LoD2", "LoD3"}
        for _lod, s in d.items():
            assert {"features_median", "sigma_median", "pos_error_median", "rot_error_median_deg", "failures",
                    "frames"} <= set(s)
            assert s["frames"] == 2 and 0 <= s["failures"] <= 2
    s3 = doc["methods"]["sobel"]["LoD3"]
    # LoD3 is the model the images were made from: from 1 m / 1 deg off, the fixes are decimetre-good
    assert s3["failures"] == 0 and s3["pos_error_median"] < 0.3 and s3["rot_error_median_deg"] < 0.5
    assert len(s3["sigma_median"]) == 3 and all(0 < x < 0.3 for x in s3["sigma_median"])
    # the window boxes are LoD3 detail: LoD3 gives more matched features than LoD2
    assert s3["features_median"] > doc["methods"]["sobel"]["LoD2"]["features_median"]
    # the same priors for every method and LoD
    recs = doc["records"]
    assert [r["prior_pos_error"] for r in recs["sobel"]["LoD2"]] == [r["prior_pos_error"] for r in
                                                                      recs["mask_canny"]["LoD3"]]


def test_compare_lod_bad_method(box_drive):
    from fusionloc.errors import ConfigError

    with pytest.raises(ConfigError, match="nope"):
        _run(["compare-lod", str(box_drive), "--methods", "sobel,nope"])


def test_compare_lod_on_simulated_drive(small_drive, tmp_path):
    """The synthetic canyon (CityGML LoD2/LoD3, photo-like images, Cityscapes masks) goes through end to end;
    every frame gives a record with the true errors or a reason."""
    from fusionloc.config import load_config
    from fusionloc.datasets.drive import load_drive
    from fusionloc.matching.commands import compare_lod

    cfg = load_config(None, {"drive": {"path": str(small_drive)}})
    res = compare_lod(load_drive(small_drive), cfg, ["mask_canny"], max_frames=2, progress=False)
    for lod in ("LoD2", "LoD3"):
        s = res["methods"]["mask_canny"][lod]
        assert s["frames"] == 2 and s["features_median"] > 0
        for r in res["records"]["mask_canny"][lod]:
            assert r["prior_pos_error"] == pytest.approx(5.0)
            assert r["ok"] == (r["pos_error"] is not None) and (r["ok"] or r["reason"])
            assert r["n_features"] > 100  # ORB finds keypoints in the photo
