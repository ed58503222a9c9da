"""The ``model_edges`` matcher: the steps of one frame (see the package docstring)."""

from __future__ import annotations

import time

import numpy as np

from fusionloc.geometry import inv_T, se3_log
from fusionloc.matching.model_edges.config import ModelEdgesConfig
from fusionloc.matching.model_edges.cost import associate, bins_for, robust_weight
from fusionloc.matching.model_edges.edges import ModelEdges, RenderEdges
from fusionloc.matching.model_edges.pyramid import EdgeLevel, ImageGradients, image_gradients, image_pyramid
from fusionloc.matching.model_edges.search import Candidate, EdgeSearch, EdgeSets, along_street_starts
from fusionloc.matching.region_align import region_align
from fusionloc.matching.registry import MatcherBase, MatcherFix, MatchResult, register_matcher
from fusionloc.types import CameraModel, Correspondences


class _Failed(Exception):
    """A frame the matcher gives up on, with the reason."""


@register_matcher("model_edges")
class ModelEdgesMatcher(MatcherBase):
    """Model-edge alignment matcher (estimates the pose itself)."""

    name = "model_edges"
    # the frontend hands over the prior's render uncast: after a region search that moved, it is not needed
    defers_render = True

    def __init__(self, cfg=None):
        if cfg is None:
            cfg = ModelEdgesConfig()
        elif not isinstance(cfg, ModelEdgesConfig):
            cfg = getattr(cfg, "model_edges", None) or ModelEdgesConfig()
        self.cfg: ModelEdgesConfig = cfg
        self.trace: list = []

    def render_camera(self, camera: CameraModel) -> CameraModel:
        """The camera the frontend should render this matcher's virtual image with (render_width)."""
        f = min(1.0, self.cfg.render_width / camera.width)
        return camera if f >= 1.0 else camera.scaled(f)

    def _coarse_kinds(self) -> tuple[str, ...]:
        cfg = self.cfg
        if cfg.skyline_edges is True:
            return ("silhouette",)
        return tuple(k for k in cfg.coarse_edge_kinds if k in cfg.edge_kinds) or tuple(cfg.edge_kinds)

    def prepare(self, image: np.ndarray, camera: CameraModel) -> ImageGradients:
        """The image's gradient pyramid (step 1's part that neither the prior nor the masks enter)."""
        full_cam = _image_camera(self.render_camera(camera), image.shape[1], image.shape[0])
        return image_gradients(image, full_cam, self.cfg)

    # -------------------------------------------------------------------------------------------- match
    def match(self, image: np.ndarray, mask: np.ndarray | None, render, vc,
              sky: np.ndarray | None = None, refine_masks=None,
              prepared: ImageGradients | None = None) -> MatchResult:
        """Align the model edges of ``render`` (the model at the prior pose) to ``image``.  mask: (H,W) bool
        building mask or None; sky: (H,W) bool sky mask or None (from a Cityscapes mask: the region search
        then knows where the model must not be); vc: the VirtualCamera (re-renders; None = no re-render).
        refine_masks(T_world_cam) -> (mask, sky): unrefined computed masks refined by the model at a pose;
        given, the region search runs on the unrefined ones (region_first_cost) and the edges on the masks
        refined at its pose.  prepared: ``prepare(image, ...)``, made ahead (else step 1 makes it)."""
        if self.cfg.skyline_edges is True and sky is None:  # no sky to take the outline of: the photo's edges
            plain = type(self)(self.cfg.model_copy(update={"skyline_edges": False}))
            return plain.match(image, mask, render, vc, sky=sky, refine_masks=refine_masks, prepared=prepared)
        t0 = time.perf_counter()
        if refine_masks is not None and self.cfg.computed_masks_refined_at == "both":
            return self._match_both(image, mask, sky, render, vc, refine_masks, t0, prepared)
        info: dict = {"seconds": {}}
        try:
            fix, corr = self._match_once(image, mask, sky, render, vc, refine_masks, info, prepared)
        except _Failed as e:
            return self._fail(str(e), info, t0)
        info["seconds"]["total"] = time.perf_counter() - t0
        return MatchResult(correspondences=corr, fix=fix, info=info)

    def _match_once(self, image, mask, sky, render, vc, refine_masks, info: dict,
                    prepared: ImageGradients | None = None) -> tuple[MatcherFix, Correspondences]:
        """The steps of one frame on one set of masks (refine_masks: as match); raises _Failed."""
        full_cam = _image_camera(render.camera, image.shape[1], image.shape[0])
        T_prior = np.asarray(render.T_world_cam, float)
        if refine_masks is not None:
            T_start, start_edges, region_moved = self._region_start(vc, full_cam, mask, sky, render, info,
                                                                    self.cfg.region_first_cost)
            t1 = time.perf_counter()
            mask, sky = refine_masks(T_start)
            info["seconds"]["refine_masks"] = time.perf_counter() - t1
            info["masks_refined_offset_m"] = float(np.linalg.norm(T_start[:3, 3] - T_prior[:3, 3]))
            levels = self._image_edges(image, mask, sky, full_cam, info, prepared)
        else:
            levels = self._image_edges(image, mask, sky, full_cam, info, prepared)
            T_start, start_edges, region_moved = self._region_start(vc, full_cam, mask, sky, render, info)
        sets_start = self._model_edges(start_edges, render, full_cam.width, info)
        search = EdgeSearch(self.cfg, levels, T_prior, vc, self.render_camera(full_cam), full_cam.width,
                            mask is not None, self._coarse_kinds())
        # the along-street multi-start and the basin hops are the search without a region search
        wide = not info["region_ran"] or self.cfg.search_after_region
        best, me_fine, rivals, probes = self._search(search, T_start, sets_start, render, region_moved, wide, info)
        return self._fix(best, me_fine, rivals, probes, levels[0], full_cam, T_prior, info)

    def _match_both(self, image, mask, sky, render, vc, refine_masks, t0: float,
                    prepared: ImageGradients | None = None) -> MatchResult:
        """computed_masks_refined_at 'both': the search on the masks refined at the prior, and where it finds
        no fix, the region-pose order's fix if it lies within orders_agree_sigmas of the prior order's
        candidate (two cuts drawn from different poses that end at one pose are no circular pull of
        either); the record says which order gave the fix (mask_order) and why the other refused."""
        info_r: dict = {"seconds": {}}
        try:
            got_r, why_r = self._match_once(image, mask, sky, render, vc, refine_masks, info_r, prepared), ""
        except _Failed as e:
            got_r, why_r = None, str(e)
        info: dict = {"seconds": {}}
        t1 = time.perf_counter()
        mask_p, sky_p = refine_masks(np.asarray(render.T_world_cam, float), prior_band=True)
        info["seconds"]["refine_masks"] = time.perf_counter() - t1
        other = {"reason": why_r, "T_candidate": info_r.get("T_candidate"), "seconds": info_r["seconds"]}
        try:
            fix, corr = self._match_once(image, mask_p, sky_p, render, vc, None, info, prepared)
            info.update(mask_order="prior", other_order=other)
        except _Failed as e:
            d = orders_sigma(info, info_r, got_r[0].cov) if got_r is not None else None
            other["sigmas_apart"] = d
            if d is None or d > self.cfg.orders_agree_sigmas:
                why = str(e) if got_r is None or d is None else "the two mask orders disagree"
                return self._fail(why, dict(info, other_order=other), t0)
            fix, corr = got_r
            info = dict(info_r, mask_order="region_pose", other_order={"reason": str(e), "sigmas_apart": d,
                                                                         "T_candidate": info.get("T_candidate"),
                                                                         "seconds": info["seconds"]})
        info["seconds"]["total"] = time.perf_counter() - t0
        return MatchResult(correspondences=corr, fix=fix, info=info)

    # -------------------------------------------------------------------------------------------- steps
    def _image_edges(self, image, mask, sky, full_cam: CameraModel, info: dict,
                     prepared: ImageGradients | None = None) -> list[EdgeLevel]:
        """Step 1: the image's edge pyramid."""
        t0 = time.perf_counter()
        levels = image_pyramid(image, mask, sky, full_cam, self.cfg, prepared)
        info["seconds"]["image_edges"] = time.perf_counter() - t0
        info["n_image_edge_px"] = int(levels[0].n_edge_px)
        if levels[0].n_edge_px < self.cfg.min_image_edge_px:
            raise _Failed("too few image edges")
        return levels

    def _region_start(self, vc, full_cam: CameraModel, mask, sky, render, info: dict,
                      cost: str | None = None) -> tuple[np.ndarray, RenderEdges | None, bool]:
        """Step 2: the start pose, inside the edges' basin: the region search's pose where it beats the
        prior's cost (and its render has enough edges), else the prior.  cost: the region cost (None:
        cfg.region_cost).  Returns (T_start, its render's edges or None for the prior's render, whether the
        start moved)."""
        cfg = self.cfg
        T_prior = np.asarray(render.T_world_cam, float)
        info["region_ran"] = region_ran = cfg.region_search and mask is not None and vc is not None
        if not region_ran:
            return T_prior, None, False
        t1 = time.perf_counter()
        ra = region_align(vc, full_cam, mask, sky, T_prior, sigma_m=cfg.region_sigma_m,
                          sigma_deg=cfg.region_sigma_deg, width=cfg.region_width,
                          samples=cfg.region_samples, iterations=cfg.region_iterations,
                          elites=min(cfg.region_elites, cfg.region_samples), smoothing=cfg.region_smoothing,
                          occluder_weight=cfg.region_occluder_weight,
                          nonbuilding_weight=cfg.region_nonbuilding_weight,
                          cost=cost or cfg.region_cost,
                          sky_miss_weight=cfg.region_sky_miss_weight)
        info.update(region_cost=ra.cost, region_cost_prior=ra.cost_prior, region_hypotheses=ra.hypotheses,
                    region_sigma_m=cfg.region_sigma_m, region_sigma_deg=cfg.region_sigma_deg,
                    T_region=np.asarray(ra.T_world_cam, float).tolist())
        out: tuple[np.ndarray, RenderEdges | None, bool] = (T_prior, None, False)
        if ra.cost < ra.cost_prior:
            re_start = RenderEdges(vc.render(self.render_camera(full_cam), ra.T_world_cam), cfg, full_cam.width)
            if re_start.n_edge_px >= cfg.min_points:  # else keep the prior's view
                out = (ra.T_world_cam, re_start, True)
        info["seconds"]["region"] = time.perf_counter() - t1
        return out

    def _model_edges(self, start_edges: RenderEdges | None, render, full_width: int, info: dict) -> EdgeSets:
        """Step 3: the model's edge samples at the start pose (start_edges None: the prior's render)."""
        t1 = time.perf_counter()
        re_ = start_edges if start_edges is not None else RenderEdges(render, self.cfg, full_width)
        sets = re_.sets(self._coarse_kinds())
        info["seconds"]["model_edges"] = time.perf_counter() - t1
        info["n_model_edge_px"] = re_.n_edge_px
        if len(sets[0].xyz) < self.cfg.min_points:
            raise _Failed("too few model edges")
        return sets

    def _search(self, search: EdgeSearch, T_start: np.ndarray, sets_start: EdgeSets, render, region_moved: bool,
                wide: bool, info: dict) -> tuple[Candidate, ModelEdges, list[np.ndarray], list[Candidate]]:
        """Step 4: coarse to fine from the start (the along-street multi-start and basin hops where no
        region search ran: they are the search without it), local candidates, rivals, the refinement at a
        fresh render, the probes along the street.  Returns the best candidate, its finest samples, the rivals'
        tangent offsets and the probes."""
        cfg = self.cfg
        t2 = time.perf_counter()
        starts = along_street_starts(T_start, cfg) if wide else [T_start]
        cands = search.coarse_to_fine(starts, T_start, sets_start)
        local_rivals: list[Candidate] = []
        if cfg.local_candidate and len(search.order) > 1 and (wide or cfg.region_local_candidates is not False):
            # the start (and the prior, where the region search moved away from it) refined on the finest
            # level only: wins when it is already good (the coarse levels can be pulled away by occluders
            # that a photo has and the model lacks, the region search by buildings the model lacks)
            local = [(T_start, sets_start)]
            if region_moved:
                local.append((search.T_prior, RenderEdges(render, cfg, search.full_width).sets(self._coarse_kinds())))
            if cfg.region_local_candidates == "rivals" and not wide:
                local_rivals = search.add_local([], local)  # refined, but never the fix
            else:
                cands = search.add_local(cands, local)
        info["start_renders"] = search.n_start_renders
        best, cands = search.hop(cands[0], cands, enabled=wide)
        info["hops"] = search.n_hops
        rivals = search.rivals(best, cands + local_rivals)
        info["rivals"] = len(rivals)
        # the start and the prior refined alone, kept for judging a rule on rivals against a reference
        info["T_local"] = [np.asarray(c.T, float).tolist() for c in local_rivals]
        info["local_cost_ratios"] = [float(c.cost / best.cost) if best.cost > 0 else 1.0 for c in local_rivals]
        best, me_fine = search.refine_at_fresh_render(best)
        probes = search.probe(best)
        self.trace = best.trace
        if search.n_rerenders:
            info["seconds"]["rerender"] = search.rerender_seconds
        info["seconds"]["optimise"] = time.perf_counter() - t2 - search.rerender_seconds
        info.update(iterations=search.n_iterations, rerenders=search.n_rerenders, starts=len(starts),
                    final_cost=float(best.cost))
        return best, me_fine, rivals, probes

    def _fix(self, best: Candidate, me: ModelEdges, rivals: list[np.ndarray], probes: list[Candidate], lvl: EdgeLevel,
             full_cam: CameraModel, T_prior: np.ndarray, info: dict) -> tuple[MatcherFix, Correspondences]:
        """Step 5: the final residuals on the finest level (full-image pixels), the gates and the
        covariance (normal matrix scaled by sigma0^2, inflated for correlated neighbouring samples, plus the
        rivals' second moment, widened towards probes whose cost the covariance does not explain)."""
        cfg, T = self.cfg, best.T
        Wf, Hf = full_cam.width, full_cam.height
        a = associate(T, me, lvl, cfg.dt_truncate_px, bins_for(me.theta, cfg.n_orientation_bins), True)
        sx = lvl.camera.width / Wf
        k = cfg.loss_scale_px
        inl = a.valid & (np.abs(a.r) <= 3 * k)
        n_in = int(inl.sum())
        r_full = a.r[inl] / sx
        J_full = a.J[inl] / sx
        w = robust_weight(a.r[inl], cfg.loss, k)
        info["n_points"] = int(len(me.xyz))
        info["n_inliers"] = n_in
        info["inlier_fraction"] = inlier_fraction = n_in / max(1, int(a.valid.sum() + (~a.valid).sum()))
        rms = float(np.sqrt(np.sum(w * r_full**2) / max(np.sum(w), 1e-9))) if n_in else float("inf")
        info["final_residual_px"] = rms
        jump_m = float(np.linalg.norm(T[:3, 3] - T_prior[:3, 3]))
        jump_deg = float(np.rad2deg(np.linalg.norm(se3_log(inv_T(T_prior) @ T)[:3])))
        info["jump_m"], info["jump_deg"] = jump_m, jump_deg
        # where the search ended, kept for a refused frame too: whether a gate refused a right pose is
        # judged from it against a reference
        info["T_candidate"] = np.asarray(T, float).tolist()
        if n_in < cfg.min_points:
            raise _Failed("too few edge inliers")
        if jump_m > cfg.max_jump_m or jump_deg > cfg.max_jump_deg:
            raise _Failed("jump beyond the gates")
        if inlier_fraction < cfg.min_inlier_fraction:
            raise _Failed("too few edge inliers")
        if rms * sx > cfg.max_final_residual_px:
            raise _Failed("no alignment (residual too large)")

        p = w / cfg.sigma_px**2
        N = J_full.T @ (p[:, None] * J_full)
        try:
            if np.linalg.cond(N) > 1e12:
                raise np.linalg.LinAlgError
            Qxx = np.linalg.inv(N)
        except np.linalg.LinAlgError:
            raise _Failed("degenerate edge geometry") from None
        sigma0_sq = float(np.sum(p * r_full**2) / max(n_in - 6, 1))
        s = {"aposteriori": sigma0_sq, "apriori": 1.0, "max": max(1.0, sigma0_sq)}[cfg.covariance_scale]
        inflation = max(1.0, cfg.correlation_length_px / max(me.spacing_px * sx, 1e-9))
        cov = s * inflation * Qxx
        # cov = s * inflation * N^-1 with N = H_fwd / (sx sigma_px)^2, H_fwd the Hessian of the level cost's
        # model-to-image part; the image-to-model part adds reverse_weight times as much
        rw = cfg.reverse_weight if cfg.reverse_on_finest else 0.0
        scale = (1 + rw) * s * inflation * (sx * cfg.sigma_px) ** 2
        cov, info["weak_probes"] = widen_towards_probes(cov, best, probes, scale)
        if cfg.probe_secant_floor is True:  # 'computed_masks' unresolved: the drive gave its masks
            cov = secant_floor(cov, best, probes, scale, cfg.probe_floor_units)
        # each probe's distance from the fix (m) and its cost above the fix's in log-likelihood units
        info["probes"] = [[float(np.linalg.norm(p.T[:3, 3] - T[:3, 3])), float((p.cost - best.cost) / scale)]
                          for p in probes]
        info["rival_sigmas"] = rival_sigmas(cov, rivals)
        info["cov_before_rivals"] = np.asarray(cov, float).tolist()
        info["rival_offsets"] = [np.asarray(xi, float).tolist() for xi in rivals]
        weak = weakness(info["rival_sigmas"], info["probes"], cfg)
        if weak and cfg.ambiguous_fix == "refuse":
            raise _Failed(weak)
        for xi in rivals:  # a two-point mixture around the solution: its second moment
            cov = cov + np.outer(xi, xi)
        cov = 0.5 * (cov + cov.T)
        info.update(sigma0=float(np.sqrt(sigma0_sq)), cov_inflation=inflation, spacing_px=me.spacing_px)

        uv_full = np.column_stack([(a.foot[inl, 0] + 0.5) / sx - 0.5,
                                   (a.foot[inl, 1] + 0.5) / (lvl.camera.height / Hf) - 0.5])
        corr = Correspondences(uv=uv_full, xyz=me.xyz[inl], surface_class=me.cls[inl], method=self.name,
                               n_features=int(len(me.xyz)), n_matched=n_in, n_off_model=0, uv_virtual=me.uv[inl])
        fix = MatcherFix(T_world_cam=T, cov=cov, n_inliers=n_in, residual_rms_px=rms,
                         sigma0=float(np.sqrt(sigma0_sq)), iterations=int(info.get("iterations", 0)))
        return fix, corr

    def _fail(self, reason: str, info: dict, t0: float) -> MatchResult:
        info = dict(info, seconds=dict(info.get("seconds", {}), total=time.perf_counter() - t0))
        empty = Correspondences(uv=np.zeros((0, 2)), xyz=np.zeros((0, 3)), surface_class=np.zeros(0, np.uint8),
                                method=self.name, n_features=int(info.get("n_model_edge_px", 0)))
        return MatchResult(correspondences=empty, reason=reason, info=info)


def orders_sigma(info_prior: dict, info_region: dict, cov_region: np.ndarray) -> float | None:
    """How many sigmas apart the two mask orders' poses lie: the position difference of the prior order's
    candidate (T_candidate, its covariance widened by all its rivals, cov_before_rivals + rival_offsets) and
    the region order's fix (cov_region), under the sum of both covariances in world axes; None where the
    prior order ended before its covariance (a gate refused it)."""
    if "cov_before_rivals" not in info_prior or "T_candidate" not in info_region:
        return None
    T_p, T_r = np.asarray(info_prior["T_candidate"], float), np.asarray(info_region["T_candidate"], float)
    cov_p = np.asarray(info_prior["cov_before_rivals"], float)
    for xi in info_prior.get("rival_offsets", []):
        cov_p = cov_p + np.outer(xi, xi)
    R_p, R_r = T_p[:3, :3], T_r[:3, :3]
    cov_w = R_p @ cov_p[3:, 3:] @ R_p.T + R_r @ np.asarray(cov_region, float)[3:, 3:] @ R_r.T
    d = T_r[:3, 3] - T_p[:3, 3]
    try:
        return float(np.sqrt(max(d @ np.linalg.solve(cov_w, d), 0.0)))
    except np.linalg.LinAlgError:
        return None


def rival_sigmas(cov: np.ndarray, rivals: list[np.ndarray]) -> list[float]:
    """The Mahalanobis distance of each rival's tangent offset under the fix's covariance (before the rivals
    widen it): how many sigmas apart the image leaves two poses it scores alike."""
    try:
        info_matrix = np.linalg.inv(cov)
    except np.linalg.LinAlgError:
        return [float("inf")] * len(rivals)
    return [float(np.sqrt(max(xi @ info_matrix @ xi, 0.0))) for xi in rivals]


def weakness(rival_sigmas: list[float], probes: list[list[float]], cfg: ModelEdgesConfig) -> str | None:
    """Why a fix is weak (a reason for the frame's record), or None: a rival beyond cfg.ambiguity_sigmas, or
    (with cfg.flat_probe_units > 0) a probe ([distance m, cost above the fix's in log-likelihood units]) in a
    basin of its own (farther than 0.2 m) that costs less than that more."""
    if rival_sigmas and max(rival_sigmas) > cfg.ambiguity_sigmas:
        return "ambiguous fix (a rival pose beyond the fix's sigma)"
    if cfg.flat_probe_units > 0 and any(d > 0.2 and du < cfg.flat_probe_units for d, du in probes):
        return "ambiguous fix (flat cost along the street)"
    return None


def _own_basins(best: Candidate, probes: list[Candidate]) -> list[Candidate]:
    """The probes that stay in basins of their own (one per basin)."""
    kept: list[Candidate] = []
    for p in probes:
        if not np.isfinite(p.cost) or np.linalg.norm(p.T[:3, 3] - best.T[:3, 3]) <= 0.2:
            continue  # back in the best's basin
        if any(np.linalg.norm(p.T[:3, 3] - q.T[:3, 3]) <= 0.2 for q in kept):
            continue  # a basin another probe found already
        kept.append(p)
    return kept


def secant_floor(cov: np.ndarray, best: Candidate, probes: list[Candidate], cost_scale: float,
                 floor_units: float) -> np.ndarray:
    """cov with its variance along each probe in a basin of its own raised to at least the secant's: a cost
    c_probe - c_best = du * cost_scale at a tangent offset xi is what a Gaussian with variance |xi|^2 / (2 du)
    along xi gives there; du below floor_units counts as floor_units (a cost flat up to the probe says nothing
    of how far it stays flat).  A rank-one raise along xi, nothing across it."""
    T_inv = inv_T(best.T)
    for p in _own_basins(best, probes):
        xi = se3_log(T_inv @ p.T)
        d2 = float(xi @ xi)
        n = xi / np.sqrt(d2)
        du = max((p.cost - best.cost) / cost_scale, floor_units)
        short = d2 / (2.0 * du) - float(n @ cov @ n)
        if short > 0:
            cov = cov + short * np.outer(n, n)
    return cov


def widen_towards_probes(cov: np.ndarray, best: Candidate, probes: list[Candidate],
                         cost_scale: float) -> tuple[np.ndarray, int]:
    """cov plus the second moment about the best of a mixture of the best and the probes that stay in basins
    of their own, each weighted by how likely the cost makes it against the best: cov = cost_scale * H^-1 (H
    the cost's Hessian) makes the cost a log-likelihood, exp(-(c_probe - c_best) / cost_scale) a probe's odds,
    normalised over the best (odds 1) and the probes (several probes along one flat direction share the
    mixture's weight; two that ended in one basin count once).  A flat cost or a second minimum along a
    direction gives a large sigma along it; a clearly worse one changes nothing.  Returns (cov, how many
    probes widened it by more than a hundredth of their offset squared)."""
    T_inv = inv_T(best.T)
    kept = _own_basins(best, probes)
    odds = np.array([np.exp(-min(max((p.cost - best.cost) / cost_scale, 0.0), 700.0)) for p in kept])
    weights = odds / (1.0 + odds.sum())
    for w, p in zip(weights, kept):
        xi = se3_log(T_inv @ p.T)
        cov = cov + w * np.outer(xi, xi)
    return cov, int(np.sum(weights > 0.01))


def _image_camera(render_cam: CameraModel, width: int, height: int) -> CameraModel:
    """The camera of the full image, from the render's (which may be a scaled copy of it)."""
    cam = render_cam if (render_cam.width, render_cam.height) == (width, height) else \
        render_cam.scaled(width / render_cam.width)
    if (cam.width, cam.height) != (width, height):
        cam = CameraModel(width, height, cam.fx, cam.fy, cam.cx, cam.cy, cam.dist)
    return cam
