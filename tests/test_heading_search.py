"""The heading search keeps a fix only from the heading whose silhouette fits the masks best: a fix another
start found in a worse-fitting heading is refused, with the reason and every start's outcome recorded."""

from __future__ import annotations

import numpy as np

from fusionloc.frame_loop import HEADING_NOT_BEST, best_of, camera_heading_deg, heading_starts
from fusionloc.geometry import R_BODY_CAM_FORWARD, body_pose_from_heading
from fusionloc.types import FrameRecord, Reason


def _camera(heading_deg: float) -> np.ndarray:
    """A level camera at the origin looking along ``heading_deg`` (counter-clockwise from +x)."""
    T = body_pose_from_heading(np.zeros(3), np.radians(heading_deg))
    T[:3, :3] = T[:3, :3] @ R_BODY_CAM_FORWARD
    return T


def _start(heading_deg: float, cost: float, ok: bool, inliers: int = 0, at=(0.0, 0.0)) -> FrameRecord:
    T = _camera(heading_deg)
    T[:2, 3] = at
    return FrameRecord(t=0.0, lod=2, method="model_edges", ok=ok, n_inliers=inliers,
                       reason="" if ok else "ambiguous fix (a rival pose beyond the fix's sigma)",
                       reason_code=Reason.OK if ok else Reason.MATCHER_FAILED,
                       T_world_cam=T if ok else None, cov=np.eye(6) * 1e-4 if ok else None,
                       match_info={"T_region": T.tolist(), "region_cost": cost})


def test_camera_heading_is_the_optical_axis_direction():
    for h in (-135.0, 0.0, 30.0, 179.0):
        assert abs(camera_heading_deg(_camera(h)) - h) < 1e-9
    assert [round(camera_heading_deg(T)) for T in heading_starts(_camera(10.0), 4)] == [10, 100, -170, -80]


def test_a_compass_keeps_the_heading_starts_whose_basins_cover_twice_its_sigma():
    """8 starts 45 deg apart, each covering half a spacing: a 15 deg compass (30 deg searched) keeps the
    compass heading and its two neighbours, a 5 deg one the compass heading alone."""
    assert [round(camera_heading_deg(T)) for T in heading_starts(_camera(10.0), 8, 30.0)] == [10, 55, -35]
    assert [round(camera_heading_deg(T)) for T in heading_starts(_camera(10.0), 8, 10.0)] == [10]
    assert len(heading_starts(_camera(10.0), 8, 360.0)) == 8


def test_a_fix_from_a_worse_fitting_heading_is_refused():
    """The start that fits best (cost 57 at 0 deg) failed; the only fix (more inliers than any) came from a
    start that ended at 105 deg with six times the cost: no fix, the best start's reason named."""
    recs = [_start(0.0, 57.0, False), _start(1.0, 60.0, False), _start(105.0, 356.0, True, 900),
            _start(-128.0, 350.0, False)]
    best = best_of(recs)
    assert not best.ok and best.T_world_cam is None
    assert best.reason.startswith(HEADING_NOT_BEST) and "ambiguous fix" in best.reason
    assert best.match_info["heading_fixes"] == 0 and len(best.match_info["headings_tried"]) == 4


def test_a_fix_from_the_best_fitting_heading_is_kept_even_with_fewer_inliers():
    """Two fixes: one in the best-fitting heading (found by a neighbouring start, 3 deg from the best region
    pose), one 120 deg away with more inliers: the first wins."""
    recs = [_start(-3.0, 52.0, False), _start(0.0, 53.0, True, 500), _start(120.0, 390.0, True, 800),
            _start(-150.0, 300.0, False)]
    best = best_of(recs)
    assert best.ok and abs(camera_heading_deg(best.T_world_cam)) < 1e-9
    assert best.match_info["heading_fixes"] == 1
    tried = best.match_info["headings_tried"]
    assert [t["ok"] for t in tried] == [False, True, True, False] and tried[2]["region_cost"] == 390.0


def test_a_fix_one_start_spacing_away_is_not_the_best_heading():
    """With 4 starts (90 deg apart) a fix whose region pose ended 50 deg from the best one lies beyond half
    the spacing (45 deg) and is refused; across the +-180 deg seam 40 deg is within it."""
    assert not best_of([_start(170.0, 50.0, False), _start(-140.0, 60.0, True, 700), _start(80.0, 300.0, False),
                        _start(-10.0, 310.0, False)]).ok
    assert best_of([_start(170.0, 50.0, False), _start(-150.0, 60.0, True, 700), _start(80.0, 300.0, False),
                    _start(-10.0, 310.0, False)]).ok


def test_a_fix_from_the_best_heading_but_another_place_is_refused():
    """The best-fitting start (cost 50) failed; another start ended 6 deg from its heading but 10.5 m from its
    region position, twice the cost: with the region search's own position error (2 m) that is another pose (two
    such errors explain up to 8.6 m), so no fix; 3 m away it is the same pose and its fix is kept."""
    far = [_start(1.0, 50.0, False), _start(-6.0, 106.0, True, 400, at=(10.5, 0.0)), _start(130.0, 306.0, False)]
    assert best_of(far).ok  # by heading alone, as without the position error
    refused = best_of(far, region_sigma_m=2.0)
    assert not refused.ok and refused.reason.startswith(HEADING_NOT_BEST)
    near = [_start(1.0, 50.0, False), _start(-6.0, 56.0, True, 400, at=(3.0, 0.0)), _start(130.0, 306.0, False)]
    assert best_of(near, region_sigma_m=2.0).ok


def test_starts_around_a_compass_keep_their_own_spacing():
    """Three compass starts 45 deg apart: a fix whose region pose ended 40 deg from the best one is another
    heading (beyond 22.5 deg), though three starts all round would be 120 deg apart."""
    recs = [_start(0.0, 50.0, False), _start(40.0, 60.0, True, 700), _start(-45.0, 300.0, False)]
    assert best_of(recs).ok  # taken as all round: within 60 deg
    refused = best_of(recs, spacing_deg=45.0)
    assert not refused.ok and refused.reason.startswith(HEADING_NOT_BEST)


def test_one_start_is_taken_as_it_is():
    rec = _start(90.0, 400.0, True, 300)
    assert best_of([rec]) is rec


def test_the_heading_cost_ratio_compares_the_best_heading_with_the_best_elsewhere():
    """Best 50 at 0 deg; 55 at 10 deg is the same heading, 100 at 90 deg the best elsewhere: ratio 2."""
    best = best_of([_start(0.0, 50.0, True, 500), _start(10.0, 55.0, False), _start(90.0, 100.0, False),
                    _start(180.0, 120.0, False)])
    assert best.ok and abs(best.match_info["heading_cost_ratio"] - 2.0) < 1e-12
