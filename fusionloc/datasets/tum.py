"""TUM trajectory files (``t tx ty tz qx qy qz qw``), as evo reads them."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fusionloc.errors import InputError
from fusionloc.geometry import R_from_quat_xyzw, make_T, quat_xyzw_from_R
from fusionloc.types import Trajectory


def write_tum(path: str | Path, traj: Trajectory) -> None:
    rows = []
    for t, T in zip(traj.t, traj.poses):
        q = quat_xyzw_from_R(T[:3, :3])
        rows.append([t, *T[:3, 3], *q])
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, np.asarray(rows).reshape(-1, 8), fmt="%.9f", header="timestamp tx ty tz qx qy qz qw")


def read_tum(path: str | Path, name: str = "") -> Trajectory:
    try:
        a = np.loadtxt(path, comments="#", ndmin=2)
    except (OSError, ValueError) as e:
        raise InputError(path, f"not a TUM trajectory file ({e})") from None
    if a.size == 0:
        return Trajectory(np.zeros(0), np.zeros((0, 4, 4)), name=name)
    if a.shape[1] != 8:
        raise InputError(path, f"a TUM row has 8 columns (t tx ty tz qx qy qz qw), found {a.shape[1]}")
    from fusionloc.datasets.checks import check_tum

    a = check_tum(a, Path(path))
    poses = np.stack([make_T(R_from_quat_xyzw(r[4:8]), r[1:4]) for r in a])
    return Trajectory(a[:, 0].copy(), poses, name=name or Path(path).stem)
