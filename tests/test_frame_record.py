"""FrameRecord: one JSON round trip (NaN as null, arrays as lists) and the map fix it holds."""

from __future__ import annotations

import json

import numpy as np

from fusionloc.types import FrameRecord, Reason


def test_round_trip_keeps_every_field_and_the_fix():
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 3.0]
    cov = np.diag([1e-4] * 3 + [0.01] * 3)
    r = FrameRecord(t=1.5, lod=3, method="model_edges", ok=True, frame=7, n_correspondences=120, n_inliers=90,
                    residual_rms_px=float("nan"), sigma0=1.1, T_world_cam=T, cov=cov, sigma_pos=(0.1, 0.1, 0.2),
                    h_error=0.3, along_error=-0.2, cross_error=0.22, seconds={"total": 0.4},
                    match_info={"scores": np.array([1.0, np.inf])})
    d = json.loads(json.dumps(r.to_json(), allow_nan=False))  # strict JSON
    assert d["residual_rms_px"] is None and d["match_info"]["scores"] == [1.0, None]
    back = FrameRecord.from_json(d)
    assert back.to_json() == r.to_json()
    fix = back.fix()
    assert fix.ok and np.allclose(fix.T_world_cam, T) and np.allclose(fix.cov, cov) and fix.n_inliers == 90
    assert np.isnan(fix.residual_rms_px) and fix.t == 1.5


def test_a_failed_record_gives_a_failed_fix_with_its_reason():
    r = FrameRecord(t=0.0, lod=2, method="sobel", reason="no correspondences", reason_code=Reason.NO_CORRESPONDENCES)
    back = FrameRecord.from_json(json.loads(json.dumps(r.to_json())))
    assert back.reason_code is Reason.NO_CORRESPONDENCES and back.T_world_cam is None
    fix = back.fix()
    assert not fix.ok and fix.reason == "no correspondences" and np.isnan(fix.T_world_cam).all()
