"""The focal scale by a 1-D search: the views' chamfer cost profiled over the log focal scale s, each view's pose
re-optimised at every s, so that the focal's trade against the position along the optical axis is taken out.

A fix made with a wrong focal sits where the position compensates it (a longer focal looks like a camera further
forward), in a basin of its own; a pose optimisation started there stays in it.  So each view's pose at scale
e^s also starts where that compensation predicts it (moved back along the optical axis by (e^s - 1) times the
median depth of its model edges, and a metre either side: the model's edges repeat along a street), and the best
of those starts and the neighbouring grid point's pose is kept.  Each view's own minimum (a parabola through its
lowest grid points) screens the views (a fix in a wrong basin has its minimum elsewhere); the drive's estimate is
the median of the remaining views' minima, its sigma from their scatter.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fusionloc.focal.frame import View, _joint_level
from fusionloc.matching.model_edges.config import ModelEdgesConfig


@dataclass
class FocalProfile:
    """s: the drive's log focal scale (the median of the used views' minima); sigma its 1-sigma; view_s (V,)
    each view's own minimum (NaN where its profile falls to an end of the grid); used (V,) the views in the
    estimate; grid (G,) and cost (V,G): the profile; T_world_cam: the views' poses at the grid point nearest to s."""

    s: float
    sigma: float
    view_s: np.ndarray
    used: np.ndarray
    grid: np.ndarray
    cost: np.ndarray
    T_world_cam: list[np.ndarray]
    s_summed: float = float("nan")  # the minimum of the used views' summed profile, for comparison

    @property
    def scale(self) -> float:
        return float(np.exp(self.s))


def median_depth(v: View) -> float:
    """The median depth (m) of a view's model edge samples in front of its camera."""
    z = ((v.me.xyz - v.T_world_cam[:3, 3]) @ v.T_world_cam[:3, :3])[:, 2]
    z = z[z > 0]
    return float(np.median(z)) if len(z) else 0.0


def _best_pose(v: View, s: float, T_warm: np.ndarray | None, depth: float, offsets: tuple[float, ...],
               cfg: ModelEdgesConfig, iterations: int) -> tuple[float, np.ndarray]:
    """(cost, pose) of one view at scale e^s: the best of the pose optimisations from the warm start and from the
    compensation's predicted positions."""
    starts = [] if T_warm is None else [T_warm]
    for o in offsets:
        T = np.array(v.T_world_cam, float, copy=True)
        T[:3, 3] += (o - np.expm1(s) * depth) * T[:3, 2]
        starts.append(T)
    best = (np.inf, starts[0])
    for T0 in starts:
        Ts, _, c = _joint_level([v], [T0], float(s), 0, cfg, iterations, free_focal=False)
        if c[0] < best[0]:
            best = (c[0], Ts[0])
    return best


def parabola_min(x: np.ndarray, y: np.ndarray) -> float:
    """The minimum of a parabola through the lowest point of y and its neighbours (the grid point itself where the
    fit opens downward); NaN where the lowest point is an end of the grid."""
    j = int(np.nanargmin(y))
    if j == 0 or j == len(y) - 1:
        return float("nan")
    a, b, _ = np.polyfit(x[j - 1:j + 2], y[j - 1:j + 2], 2)
    return float(-b / (2 * a)) if a > 0 else float(x[j])


def profile_focal(views: list[View], cfg: ModelEdgesConfig, max_change: float, step: float = 0.02,
                  iterations: int = 10, outlier_mad: float = 3.0, offsets: tuple[float, ...] = (-1.0, 0.0, 1.0),
                  s0: float = 0.0) -> FocalProfile:
    """The focal scale of ``views`` on a grid of spacing ``step`` within exp(s0 +- log(1 + max_change)); offsets:
    metres along the optical axis around each predicted start."""
    n = max(1, int(np.ceil(np.log1p(max_change) / step)))
    grid = s0 + step * np.arange(-n, n + 1)
    cost = np.full((len(views), len(grid)), np.nan)
    poses: list[list[np.ndarray]] = [[np.eye(4)] * len(grid) for _ in views]
    for k, v in enumerate(views):
        depth = median_depth(v)
        for order in (range(n, len(grid)), range(n - 1, -1, -1)):
            T_warm = None if order.start == n else poses[k][n]
            for j in order:
                cost[k, j], T_warm = _best_pose(v, float(grid[j]), T_warm, depth, offsets, cfg, iterations)
                poses[k][j] = T_warm
    view_s = np.array([parabola_min(grid, c) for c in cost])
    used = np.isfinite(view_s)
    if used.sum() >= 2:
        med = float(np.median(view_s[used]))
        mad = 1.4826 * float(np.median(np.abs(view_s[used] - med)))
        used &= np.abs(view_s - med) <= outlier_mad * max(mad, step / 2)
    m = int(used.sum())
    # the median of the views' minima: the summed profile leans towards the few views with the steepest costs
    s = float(np.median(view_s[used])) if m else float("nan")
    # the views share one scene and one first pass, so their scatter over sqrt(m) is not all of the error; a
    # parabola through a grid resolves its minimum to about a quarter of the spacing
    sigma = max(float(1.2533 * np.std(view_s[used], ddof=1) / np.sqrt(m)), step / 4) if m >= 2 else float("inf")
    summed = parabola_min(grid, np.sum(cost[used], axis=0)) if m else float("nan")
    near = int(np.argmin(np.abs(grid - s))) if np.isfinite(s) else n
    return FocalProfile(s, sigma, view_s, used, grid, cost, [p[near] for p in poses], summed)
