"""Absolute trajectory errors against a reference, without alignment (both already in the local ENU frame).

Why no alignment: the system claims *absolute* positions from the city model; aligning the estimate to the
reference (as evo's ``-a`` does) would hide exactly the bias we want to measure.

Conventions: positions in metres (local east-north-up), rotations reported in degrees at this edge only.
Covariances are (6,6) [rotation, translation] in the pose's own frame with T_true = T_est * Exp(xi)
(see fusionloc.types), so the NEES error is xi = Log(T_est^-1 T_ref).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from fusionloc.errors import InputError
from fusionloc.geometry import inv_T, se3_log
from fusionloc.types import Trajectory

#: (position threshold m, rotation threshold deg) -> key in ``evaluate()["recall"]``; the last three are the bins
#: of geospatial localisation benchmarks (egenioussBench), so that figures compare with theirs
RECALL_THRESHOLDS: dict[str, tuple[float, float]] = {
    "0.25m_0.5deg": (0.25, 0.5),
    "0.5m_1deg": (0.5, 1.0),
    "1m_2deg": (1.0, 2.0),
    "5m_5deg": (5.0, 5.0),
    "0.5m_2deg": (0.5, 2.0),
    "2m_5deg": (2.0, 5.0),
    "5m_10deg": (5.0, 10.0),
}


def recall_label(key: str) -> str:
    """'0.5m_2deg' -> '0.5 m / 2°' for tables."""
    d, a = RECALL_THRESHOLDS[key]
    return f"{d:g} m / {a:g}°"

#: timestamps of the estimate and the reference must agree to this (s)
TIME_TOLERANCE_S = 1e-3

#: segment length of the relative error (m of reference path)
SEGMENT_M = 10.0


def match_frames(est: Trajectory, ref: Trajectory, tol: float = TIME_TOLERANCE_S) -> np.ndarray:
    """Index into ``ref`` for every frame of ``est`` (nearest time); raises InputError if any is > tol away."""
    if len(ref) == 0:
        raise InputError(ref.name or "reference", "the reference trajectory is empty")
    t_ref = np.asarray(ref.t, float)
    order = np.argsort(t_ref)
    ts = t_ref[order]
    t_est = np.asarray(est.t, float)
    pos = np.clip(np.searchsorted(ts, t_est), 1, max(len(ts) - 1, 1))
    lo = np.clip(pos - 1, 0, len(ts) - 1)
    hi = np.clip(pos, 0, len(ts) - 1)
    pick = np.where(np.abs(ts[lo] - t_est) <= np.abs(ts[hi] - t_est), lo, hi)
    dt = np.abs(ts[pick] - t_est)
    bad = np.nonzero(dt > tol)[0]
    if len(bad):
        k = int(bad[0])
        raise InputError(est.name or "estimate",
                         f"{len(bad)} of {len(est)} timestamps have no reference pose within {tol * 1e3:g} ms "
                         f"(first: t={t_est[k]:.6f}, nearest reference {ts[pick[k]]:.6f})")
    return order[pick]


def _travel_directions(ref_poses: np.ndarray) -> np.ndarray:
    """(N,2) unit horizontal direction of travel of the reference (central differences of positions);
    where the reference stands still, its body x axis (forward) projected onto the ground."""
    p = ref_poses[:, :2, 3]
    if len(p) >= 2:
        d = np.gradient(p, axis=0)
    else:
        d = np.zeros_like(p)
    n = np.linalg.norm(d, axis=1)
    fwd = ref_poses[:, :2, 0]
    still = n < 1e-6
    d[still] = fwd[still]
    n = np.linalg.norm(d, axis=1)
    n[n < 1e-12] = 1.0
    return d / n[:, None]


def per_frame_errors(est: Trajectory, ref: Trajectory) -> dict[str, np.ndarray]:
    """Per-frame errors (arrays of length len(est)) for plots; NaN where the estimate is not finite.

    Keys: t, idx_ref, dx, dy, dz (est - ref, ENU), h, v (|dz|), e3d, along, cross (signed; cross is positive
    to the left of the direction of travel), rot_deg, nees (NaN without a finite, invertible covariance),
    nees_rot and nees_pos (3-DoF: the rotation and the translation each against its own marginal covariance;
    a reference whose attitude is derived from its track, roll 0, puts its own error into the rotation's).
    """
    idx = match_frames(est, ref)
    P = np.asarray(est.poses, float)
    R = np.asarray(ref.poses, float)[idx]
    n = len(P)
    d = P[:, :3, 3] - R[:, :3, 3]
    h = np.linalg.norm(d[:, :2], axis=1)
    e3d = np.linalg.norm(d, axis=1)
    fwd = _travel_directions(R)
    left = np.column_stack([-fwd[:, 1], fwd[:, 0]])
    along = np.einsum("ij,ij->i", d[:, :2], fwd)
    cross = np.einsum("ij,ij->i", d[:, :2], left)
    finite = np.isfinite(P).all(axis=(1, 2))
    rot = np.full(n, np.nan)
    nees = np.full(n, np.nan)
    nees_rot, nees_pos = np.full(n, np.nan), np.full(n, np.nan)
    if finite.any():
        dR = np.einsum("nji,njk->nik", R[finite, :3, :3], P[finite, :3, :3])  # R_ref^T R_est
        rot[finite] = np.degrees(np.linalg.norm(Rotation.from_matrix(dR).as_rotvec(), axis=1))
    cov = None if est.cov is None else np.asarray(est.cov, float)
    if cov is not None:
        use = finite & np.isfinite(cov).all(axis=(1, 2))
        if use.any():
            xi = se3_log(np.linalg.inv(P[use]) @ R[use])
            for out, part in ((nees, slice(0, 6)), (nees_rot, slice(0, 3)), (nees_pos, slice(3, 6))):
                out[use] = _mahalanobis_sq(xi[:, part], cov[use][:, part, part])
    nan = ~finite
    for a in (d, h, e3d, along, cross):
        a[nan] = np.nan
    return {"t": np.asarray(est.t, float), "idx_ref": idx, "dx": d[:, 0], "dy": d[:, 1], "dz": d[:, 2],
            "h": h, "v": np.abs(d[:, 2]), "e3d": e3d, "along": along, "cross": cross, "rot_deg": rot,
            "nees": nees, "nees_rot": nees_rot, "nees_pos": nees_pos}


def _mahalanobis_sq(x: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """x_k^T cov_k^-1 x_k for (N,d) x and (N,d,d) cov; NaN where a covariance is singular."""
    out = np.full(len(x), np.nan)
    try:
        out[:] = np.einsum("ni,ni->n", x, np.linalg.solve(cov, x[:, :, None])[:, :, 0])
    except np.linalg.LinAlgError:  # a singular covariance somewhere: go frame by frame
        for k in range(len(x)):
            try:
                out[k] = float(x[k] @ np.linalg.solve(cov[k], x[k]))
            except np.linalg.LinAlgError:
                pass
    return out


def relative_errors(est: Trajectory, ref: Trajectory, segment_m: float = SEGMENT_M) -> np.ndarray:
    """Translation error (m) of the relative motion over every reference segment of ``segment_m`` metres:
    for each start frame i, the first frame j with path(j) - path(i) >= segment_m;
    error = |trans(Log((T_ref_i^-1 T_ref_j)^-1 (T_est_i^-1 T_est_j)))| (evo's RPE translation part)."""
    idx = match_frames(est, ref)
    P = np.asarray(est.poses, float)
    R = np.asarray(ref.poses, float)[idx]
    if len(R) < 2:
        return np.zeros(0)
    step = np.linalg.norm(np.diff(R[:, :3, 3], axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(step)])
    j_of_i = np.searchsorted(s, s + segment_m - 1e-9)
    out = []
    for i, j in enumerate(j_of_i):
        if j >= len(R):
            break
        if not (np.isfinite(P[i]).all() and np.isfinite(P[j]).all()):
            continue
        d_ref = inv_T(R[i]) @ R[j]
        d_est = inv_T(P[i]) @ P[j]
        out.append(np.linalg.norm((inv_T(d_ref) @ d_est)[:3, 3]))
    return np.asarray(out, float)


def _f(x) -> float | None:
    """A JSON-safe float: None where undefined (no data), never NaN."""
    x = float(x)
    return x if np.isfinite(x) else None


def _median(a: np.ndarray) -> float | None:
    a = a[np.isfinite(a)]
    return _f(np.median(a)) if len(a) else None


def _rmse(a: np.ndarray) -> float | None:
    a = a[np.isfinite(a)]
    return _f(np.sqrt(np.mean(a**2))) if len(a) else None


def evaluate(est: Trajectory, ref: Trajectory, availability: float) -> dict:
    """Metrics of one estimated trajectory against the reference (same timestamps, within 1 ms).

    Position errors in the local ENU frame; ``recall`` counts a frame when its 3D position error < d AND its
    rotation error < a (a non-finite pose counts as a miss); ``nees_mean`` is the mean 6-DoF NEES over frames
    with a finite covariance (dof 6: an honest covariance gives about 6); None where undefined.
    ``availability`` (share of frames with a map fix) is passed through.
    """
    e = per_frame_errors(est, ref)
    rel = relative_errors(est, ref)
    return _summary(e, len(est), rel, availability)


def evaluate_fixes(t: np.ndarray, T_world_cam: np.ndarray, cov: np.ndarray | None, ref: Trajectory,
                   T_body_cam: np.ndarray, n_frames: int) -> dict:
    """Metrics of the single map fixes, with the keys of ``evaluate``.

    The fixes are camera poses (N,4,4) at times t (N,) with (N,6,6) covariances in the camera frame.  They are
    scored as body poses (T_world_cam @ T_cam_body, the covariance carried by the adjoint of T_body_cam, so
    the NEES is the camera frame's) against the body reference.  Recall counts over all ``n_frames`` frames
    of the drive (a frame without a fix is a miss); ``availability`` is the share of frames with a fix.
    """
    import gtsam  # the adjoint of a pose, in the same [rotation, translation] order as ours

    t = np.asarray(t, float)
    n = len(t)
    if n == 0:
        return _summary(None, 0, np.zeros(0), 0.0)
    T_body_cam = np.asarray(T_body_cam, float)
    poses = np.asarray(T_world_cam, float) @ inv_T(T_body_cam)
    cov_body = None
    if cov is not None:
        Ad = gtsam.Pose3(T_body_cam).AdjointMap()
        cov_body = Ad @ np.asarray(cov, float) @ Ad.T
    m = evaluate(Trajectory(t, poses, cov=cov_body), ref, availability=n / max(n_frames, 1))
    m["recall"] = {k: v * n / max(n_frames, n) for k, v in m["recall"].items()}
    return m


def _summary(e: dict[str, np.ndarray] | None, n: int, rel: np.ndarray, availability: float) -> dict:
    if e is None:  # nothing to score: every figure undefined
        e = {k: np.zeros(0) for k in ("h", "v", "e3d", "along", "cross", "rot_deg", "nees", "nees_rot", "nees_pos")}
    ok = np.isfinite(e["e3d"]) & np.isfinite(e["rot_deg"])
    recall = {}
    for key, (dm, da) in RECALL_THRESHOLDS.items():
        hit = ok & (np.nan_to_num(e["e3d"], nan=np.inf) < dm) & (np.nan_to_num(e["rot_deg"], nan=np.inf) < da)
        recall[key] = float(hit.sum() / n) if n else 0.0
    nees = e["nees"][np.isfinite(e["nees"])]
    return {
        "h_median": _median(e["h"]),
        "h_rmse": _rmse(e["h"]),
        "h_p95": _f(np.percentile(e["h"][ok], 95)) if ok.any() else None,
        "v_median": _median(e["v"]),
        "e3d_median": _median(e["e3d"]),
        "e3d_rmse": _rmse(e["e3d"]),
        "along_median": _median(np.abs(e["along"])),
        "cross_median": _median(np.abs(e["cross"])),
        "rot_median_deg": _median(e["rot_deg"]),
        "recall": recall,
        "rel_error_per_10m": _f(np.mean(rel)) if len(rel) else None,
        "nees_mean": _f(np.mean(nees)) if len(nees) else None,
        "nees_median": _f(np.median(nees)) if len(nees) else None,
        "nees_frames": int(len(nees)),
        # the 3-DoF parts, each against its marginal (3 is honest): where a reference's attitude is only
        # derived from its track, the position's is the one to judge
        "nees_rot_median": _median(e["nees_rot"]),
        "nees_pos_median": _median(e["nees_pos"]),
        "availability": float(availability),
        "frames": int(n),
        "valid_frames": int(ok.sum()),
    }
