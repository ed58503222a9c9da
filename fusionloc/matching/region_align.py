"""Coarse 6-DoF alignment of the city model's silhouette to the image's segmentation (building / sky).

Why: edge alignment has a narrow basin (a few pixels at each pyramid level) and many false minima on
repetitive facades; a prior 5 m and 5 degrees off is outside it.  The *regions* of a segmented photo give a
wide, clean basin: the model must cover the building pixels and must not cover the sky.  Pixels that are
neither (trees, cars, poles, road) are weak evidence: an occluder in front of a facade is not a missing
building, so covering them costs only ``occluder_weight``.

The cost of a pose is evaluated by ray casting the model in a tiny image (``width`` pixels wide, a few
thousand rays); a cross-entropy search (sample poses around the prior, keep the best, refit, repeat) casts
all hypotheses of an iteration in one batch.  The result is only a starting pose for the edge alignment.

Computed masks (the shipped segmentation) label pavement and cars as building and brick as vegetation; their
sky is the label they get right most often: ``cost="sky"`` scores only the model's silhouette against the sky
(a skyline match, as in Ramalingam et al.'s Skyline2GPS): sky pixels the model covers, plus the not-sky pixels
above the model's top in their column and above the horizon (a roof line the model puts too low); ``cost="horizon"``
keeps building and sky but counts missed building only above the horizon.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from fusionloc.geometry import so3_exp
from fusionloc.render.camera import ray_threads
from fusionloc.types import CameraModel


@dataclass
class RegionAlignment:
    """T_world_cam: the best pose found; cost: its cost (pixels of the small image); cost_prior: the prior's;
    hypotheses: poses evaluated; rays: rays cast."""

    T_world_cam: np.ndarray
    cost: float
    cost_prior: float
    hypotheses: int
    rays: int = 0


def region_hits(scene, rays_cam: np.ndarray, R_world_cam: np.ndarray, t_world_cam: np.ndarray) -> np.ndarray:
    """(K,P) bool: does the model cover each of the P rays (camera frame) from each of the K poses?"""
    K, P = len(R_world_cam), len(rays_cam)
    buf = np.empty((K, P, 6), np.float32)
    # R_k @ ray_p for all k, p: one batched (3,3)x(3,P) product, then into the strided half of the buffer
    buf[..., 3:] = np.matmul(R_world_cam.astype(np.float32), np.ascontiguousarray(rays_cam.T)).transpose(0, 2, 1)
    buf[..., :3] = t_world_cam[:, None, :].astype(np.float32)
    # any-hit queries: only whether the model covers a pixel matters (about twice as fast as cast_rays);
    # as wide as the frame's ray casts, so that Dask workers do not each take every core
    return scene.test_occlusions(o3d.core.Tensor.from_numpy(buf.reshape(-1, 6)),
                                 nthreads=ray_threads()).numpy().reshape(K, P)


def hit_costs(hit: np.ndarray, building: np.ndarray, sky: np.ndarray | None, occluder_weight: float,
              nonbuilding_weight: float = 0.5) -> np.ndarray:
    """(K,) cost of K poses from their (K,P) hits: building pixels the model misses + sky pixels it covers +
    occluder_weight x the other pixels it covers (fractions of each small-image pixel; building/sky are (P,)
    float32).  Without a sky mask every non-building pixel the model covers costs nonbuilding_weight (sky or
    occluder: unknown)."""
    hit = hit.astype(np.float32)
    missed = (1.0 - hit) @ building
    if sky is None:
        return missed + nonbuilding_weight * (hit @ (1.0 - building))
    other = np.clip(1.0 - building - sky, 0.0, 1.0)
    return missed + hit @ sky + occluder_weight * (hit @ other)


def sky_costs(hit: np.ndarray, sky: np.ndarray, height: int, width: int, up: np.ndarray | None = None,
              miss_weight: float = 0.5) -> np.ndarray:
    """(K,) skyline cost of K poses from their (K,P) hits on a (height, width) row-major grid: sky pixels
    the model covers + miss_weight x the not-sky pixels above the model's top in each column that look
    above the horizon (up: (K,P) bool, None = all; below it the road is no building the model lacks; trees
    and poles rise above roofs too: the lower weight).  The building/other split of a mask is not used."""
    hit = hit.astype(np.float32)
    clear = 1.0 - np.maximum.accumulate(hit.reshape(len(hit), height, width), axis=1).reshape(len(hit), -1)
    if up is not None:
        clear *= up
    return hit @ sky + miss_weight * (clear @ (1.0 - sky))


def region_costs(scene, rays_cam: np.ndarray, R_world_cam: np.ndarray, t_world_cam: np.ndarray,
                 building: np.ndarray, sky: np.ndarray | None, occluder_weight: float,
                 nonbuilding_weight: float = 0.5) -> np.ndarray:
    """(K,) cost of K poses (``hit_costs`` of ``region_hits``)."""
    return hit_costs(region_hits(scene, rays_cam, R_world_cam, t_world_cam), building, sky, occluder_weight,
                     nonbuilding_weight)


def region_align(vc, camera: CameraModel, building: np.ndarray, sky: np.ndarray | None, T_prior: np.ndarray, *,
                 sigma_m: float, sigma_deg: float, width: int = 64, samples: int = 64, elites: int = 12,
                 iterations: int = 16, occluder_weight: float = 0.1, nonbuilding_weight: float = 0.5,
                 polish_rounds: int = 10, seed: int = 0, smoothing: float = 0.7,
                 bound_sigmas: float = 3.0, settled_margin_px: int | None = 2,
                 full_every: int = 8, cost: str = "regions", sky_miss_weight: float = 0.5) -> RegionAlignment:
    """Cross-entropy search of the pose around ``T_prior`` (rotation: right perturbation in the camera frame,
    spread sigma_deg; position: world axes, spread sigma_m) minimising ``region_costs`` in an image ``width``
    pixels wide (one pixel is about a degree), then a pattern-search polish.  Deterministic.

    Settled pixels: where every pose of a batch agreed (all cover the pixel, or none does), the pixel adds the
    same cost to every pose near them, so the next batch casts only the other pixels and those within
    ``settled_margin_px`` of them (the distribution moves).  Costs are compared only within one batch, which
    always holds the best pose so far; every ``full_every``-th batch casts all pixels, and the returned costs
    are full ones.  ``settled_margin_px=None`` casts every pixel every time.

    cost: "regions" (``hit_costs``: building and sky), "sky" (``sky_costs``: the skyline alone, which needs
    the sky; a settled pixel keeps the hit its batch agreed on, since a column's top needs them all) or
    "horizon" (as "regions" with building evidence above the horizon only: pavement and cars lie below it).
    "sky" and "horizon" without a sky mask are "regions"."""
    if cost not in ("regions", "sky", "horizon"):
        raise ValueError(f"unknown region cost {cost!r}: 'regions', 'sky' or 'horizon'")
    skyline = cost == "sky" and sky is not None
    rng = np.random.default_rng(seed)
    elites = max(2, min(elites, samples))  # a covariance needs two
    R0, t0 = T_prior[:3, :3], T_prior[:3, 3]
    small = camera.scaled(min(1.0, width / camera.width))
    rays = vc.camera_rays(small)
    size = (small.width, small.height)
    b = cv2.resize(building.astype(np.float32), size, interpolation=cv2.INTER_AREA).ravel()
    s = None if sky is None else cv2.resize(sky.astype(np.float32), size, interpolation=cv2.INTER_AREA).ravel()
    sd0 = np.r_[np.full(3, np.deg2rad(sigma_deg)), np.full(3, sigma_m)]
    # the search stays within bound_sigmas of the prior: the refitted distribution would otherwise drift
    # along a flat direction far beyond what the prior allows (a model that lacks buildings the photo shows)
    bound = bound_sigmas * sd0
    floor = np.r_[np.full(3, np.deg2rad(0.05)), np.full(3, 0.02)]
    every = np.ones(len(rays), bool)
    settled_hit = np.zeros(len(rays), bool)  # what every pose of the last batch agreed on (skyline cost)
    n_rays = [0]

    def costs(X, cast=every):  # X (K,6) = [rotation vector, translation] offsets from the prior, clipped
        X = np.clip(X, -bound, bound)
        R = R0[None] @ so3_exp(X[:, :3])
        hit = region_hits(vc.scene, rays[cast], R, t0[None] + X[:, 3:])
        n_rays[0] += hit.size
        if skyline:
            full = np.broadcast_to(settled_hit, (len(X), len(rays))).copy()
            full[:, cast] = hit
            up = (R[:, 2, :] @ rays.T) > 0  # the world's z of each ray: above the horizon
            c = sky_costs(full, s, small.height, small.width, up, sky_miss_weight)
        elif cost == "horizon" and s is not None:
            up = ((R[:, 2, :] @ rays[cast].T) > 0).astype(np.float32)
            h = hit.astype(np.float32)
            bc, sc = b[cast], s[cast]
            c = ((1.0 - h) * up) @ bc + h @ sc + occluder_weight * (h @ np.clip(1.0 - bc - sc, 0.0, 1.0))
        else:
            c = hit_costs(hit, b[cast], None if s is None else s[cast], occluder_weight, nonbuilding_weight)
        return X, c, hit

    def unsettled(cast, hit):  # the pixels the next batch casts
        if settled_margin_px is None:
            return every
        open_ = np.zeros(len(rays), np.uint8)
        open_[np.flatnonzero(cast)[hit.any(axis=0) & ~hit.all(axis=0)]] = 1
        settled_hit[np.flatnonzero(cast)] = hit.all(axis=0)
        k = np.ones((2 * settled_margin_px + 1,) * 2, np.uint8)
        nxt = cv2.dilate(open_.reshape(small.height, small.width), k).ravel() > 0
        return nxt if nxt.any() else every

    mu, C = np.zeros(6), np.diag(sd0**2)
    best_x, c_prior, n, cast = np.zeros(6), np.nan, 0, every
    for it in range(iterations):
        X = mu + rng.standard_normal((samples, 6)) @ np.linalg.cholesky(C).T
        X[0] = best_x  # the best so far (at first: the prior itself) stays in the race
        cast = every if it % full_every == 0 else cast
        X, c, hit = costs(X, cast)
        n += samples
        if it == 0:
            c_prior = float(c[0])
        order = np.argsort(c, kind="stable")
        best_x = X[order[0]].copy()  # X[0] unless a pose beats it (the stable sort keeps it first on ties)
        cast = unsettled(cast, hit)
        # refit a full covariance to the elites (a sideways shift and a turn trade off against each other:
        # independent axes stall along such coupled directions), smoothed against premature collapse
        E = X[order[:elites]]
        mu = smoothing * E.mean(axis=0) + (1 - smoothing) * mu
        C = smoothing * (np.cov(E, rowvar=False) + np.diag(floor**2)) + (1 - smoothing) * C
    # polish: a pattern search (each coordinate +-step around the best, all in one batch with the best
    # itself; halve the step when nothing improves); the cross-entropy samples stop short of the minimum
    # along the coupled directions
    step = np.r_[np.full(3, np.deg2rad(1.0)), np.full(3, 0.4)]
    cast = every
    for _ in range(polish_rounds):
        X, c, hit = costs(best_x + np.vstack([np.zeros(6), np.diag(step), -np.diag(step)]), cast)
        n += len(X) - 1
        cast = unsettled(cast, hit)
        k = int(np.argmin(c))
        if k > 0 and c[k] < c[0]:
            best_x = X[k].copy()
        else:
            step = step / 2
    best_c = float(costs(best_x[None])[1][0])
    T = np.eye(4)
    T[:3, :3] = R0 @ so3_exp(best_x[:3])
    T[:3, 3] = t0 + best_x[3:]
    return RegionAlignment(T_world_cam=T, cost=best_c, cost_prior=c_prior, hypotheses=n, rays=n_rays[0])
