"""Synthetic resection problems with known answers (for the tests and bench/resection.py)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fusionloc.geometry import look_at, se3_exp
from fusionloc.resection.adjustment import project
from fusionloc.types import CameraModel, Correspondences, SurfaceClass

#: a 616x514 camera (half of Route 3's 1232x1028) with moderate barrel distortion
DEFAULT_CAMERA = CameraModel(616, 514, 560.0, 560.0, 307.5, 256.5, (-0.12, 0.03, 0.0005, -0.0003, 0.0))


@dataclass(frozen=True)
class Problem:
    corr: Correspondences
    camera: CameraModel
    T_world_cam: np.ndarray        # truth
    T_prior: np.ndarray            # perturbed start
    is_inlier: np.ndarray          # (N,) bool, truth
    uv_true: np.ndarray            # (N,2) noise-free projections of the inliers


def random_pose(rng: np.random.Generator) -> np.ndarray:
    """A street-level camera somewhere in a local frame, looking roughly horizontally."""
    eye = rng.uniform(-200, 200, 3) * np.array([1, 1, 0]) + np.array([0, 0, rng.uniform(1.5, 3.0)])
    yaw = rng.uniform(-np.pi, np.pi)
    target = eye + np.array([np.cos(yaw), np.sin(yaw), rng.uniform(-0.25, 0.1)])
    return look_at(eye, target)


def make_problem(n: int = 100, noise_px: float = 1.0, outlier_fraction: float = 0.0, seed: int = 0,
                 camera: CameraModel = DEFAULT_CAMERA, prior_m: float = 2.0, prior_deg: float = 3.0,
                 depth=(5.0, 60.0)) -> Problem:
    """Points spread over the image at random depths, Gaussian pixel noise on the inliers, outliers
    uniform over the image; the prior is the truth perturbed by about prior_m / prior_deg."""
    rng = np.random.default_rng(seed)
    T = random_pose(rng)
    n_out = int(round(outlier_fraction * n))
    uv0 = rng.uniform([0, 0], [camera.width - 1, camera.height - 1], (n, 2))
    d = rng.uniform(*depth, n)
    xn = np.column_stack([(uv0[:, 0] - camera.cx) / camera.fx, (uv0[:, 1] - camera.cy) / camera.fy])
    pc = np.column_stack([xn * d[:, None], d])
    xyz = pc @ T[:3, :3].T + T[:3, 3]
    uv_true, _ = project(T, xyz, camera)  # with distortion
    uv = uv_true + rng.normal(0.0, noise_px, uv_true.shape)
    inl = np.ones(n, bool)
    out_idx = rng.choice(n, n_out, replace=False)
    inl[out_idx] = False
    uv[out_idx] = rng.uniform([0, 0], [camera.width - 1, camera.height - 1], (n_out, 2))
    dw = rng.normal(size=3)
    dv = rng.normal(size=3)
    delta = np.concatenate([dw / np.linalg.norm(dw) * np.deg2rad(prior_deg), dv / np.linalg.norm(dv) * prior_m])
    T_prior = T @ se3_exp(delta) if (prior_m > 0 or prior_deg > 0) else T.copy()
    corr = Correspondences(uv=uv, xyz=xyz, surface_class=np.full(n, SurfaceClass.WALL, np.uint8),
                           method="synthetic", n_features=n, n_matched=n)
    return Problem(corr, camera, T, T_prior, inl, uv_true)
