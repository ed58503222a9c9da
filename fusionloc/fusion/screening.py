"""The GNSS fixes that the causal filter's innovation gate refuses, left out of the smoothers.

A smoother weighs every fix against every other.  A long NLOS run (GNSS fixes that agree with each other and
sit tens of sigma off) then outvotes the map fixes however robust each factor is: each outlier's kernel cost
saturates, and there are more GNSS fixes than map fixes.  The filter meets the run in time order, with a state
that the measurements before it confirm, and refuses it by the chi-square test of the fixes' stated sigma
(``ekf.gate_probability``).  The smoothers take the GNSS fixes the filter took: what a fix is tested against
is the information before it, never the run itself.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence

import numpy as np

from fusionloc.fusion.common import build_measurements, gnss_of, timeline_for
from fusionloc.fusion.config import FusionConfig
from fusionloc.fusion.ekf import run_ekf
from fusionloc.measurements import Measurement
from fusionloc.types import CompassFix, GnssFix, MapFix

# the latest filter run's refusals by the digest of its inputs: the pipeline runs the EKF before the smoothers
# on the same inputs, and one filter pass costs about what the compiled batch does
_latest: dict[bytes, frozenset] = {}


def inputs_digest(frame_times: np.ndarray, gnss: list[GnssFix], map_fixes: list[MapFix], T_body_cam: np.ndarray,
                  lever_arm: np.ndarray, cfg: FusionConfig, compass: Sequence[CompassFix] = ()) -> bytes:
    """A digest of everything the filter's decisions depend on."""
    h = hashlib.blake2b(digest_size=16)
    h.update(np.ascontiguousarray(frame_times, float).tobytes())
    h.update(np.array([[g.t, *g.position, *g.sigma] for g in gnss], float).tobytes())
    for f in map_fixes:
        h.update(np.r_[f.t, float(f.ok), f.lod, np.ravel(f.T_world_cam), np.ravel(f.cov)].astype(float).tobytes())
    h.update(np.r_[np.ravel(T_body_cam), np.ravel(lever_arm)].astype(float).tobytes())
    h.update(np.array([[c.t, c.heading_deg] for c in compass], float).tobytes())
    h.update(cfg.model_dump_json().encode())
    return h.digest()


def _fix_key(t: float, position: np.ndarray) -> tuple[float, ...]:
    return (float(t), *np.asarray(position, float))


def remember_refusals(digest: bytes, refused: list[Measurement]) -> None:
    """Keep the GNSS fixes a filter run on the inputs of ``digest`` refused (the latest run only)."""
    _latest.clear()
    _latest[digest] = frozenset(_fix_key(m.t, m.z) for m in gnss_of(refused))


def gnss_accepted_by_filter(frame_times: np.ndarray, gnss: list[GnssFix], map_fixes: list[MapFix],
                            T_body_cam: np.ndarray, lever_arm: np.ndarray, cfg: FusionConfig,
                            compass: Sequence[CompassFix] = ()) -> list[GnssFix]:
    """``gnss`` without the fixes that the causal filter (``run_estimator('ekf')`` on the same inputs) refuses,
    in their order."""
    digest = inputs_digest(frame_times, gnss, map_fixes, T_body_cam, lever_arm, cfg, compass)
    if digest not in _latest:
        meas = build_measurements(gnss, [f for f in map_fixes if f.ok], T_body_cam, lever_arm, cfg,
                                  cfg.map_fix.corroboration.ekf_lookahead_s, compass=compass)
        refused: list[Measurement] = []
        if meas:
            run_ekf(timeline_for(np.asarray(frame_times, float), meas, cfg), cfg, refused)
        remember_refusals(digest, refused)
    gone = _latest[digest]
    return [g for g in gnss if _fix_key(g.t, g.position) not in gone] if gone else list(gnss)
