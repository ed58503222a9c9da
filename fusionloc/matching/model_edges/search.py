"""The pose search of one frame: Levenberg-Marquardt on each pyramid level, coarse to fine from one or more
starts, candidates that compete by their finest-level cost, basin hops, rivals and the refinement at a fresh
render of the winner."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from fusionloc.geometry import inv_T, se3_exp, se3_log
from fusionloc.matching.model_edges.config import ModelEdgesConfig
from fusionloc.matching.model_edges.cost import associate, bins_for, level_cost, prior_terms, robust_weight
from fusionloc.matching.model_edges.edges import ModelEdges, RenderEdges
from fusionloc.matching.model_edges.pyramid import EdgeLevel, is_mask_only_level
from fusionloc.types import CameraModel

#: the edge samples a pose is refined with: (all kinds: finest level, coarse kinds: coarser levels,
#: silhouette: mask-only levels)
EdgeSets = tuple[ModelEdges, ModelEdges, ModelEdges]


@dataclass
class Candidate:
    """A pose being refined: its last level's cost, the pose, its trace [(level, pose)] and its edge samples."""

    cost: float
    T: np.ndarray
    trace: list = field(default_factory=list)
    sets: EdgeSets | None = None


def horizontal_axes(T_world_cam: np.ndarray) -> list[np.ndarray]:
    """The camera's forward and sideways axes made horizontal (unit world vectors)."""
    R = T_world_cam[:3, :3]
    dirs = []
    for col in (2, 0):
        d = R[:, col].copy()
        d[2] = 0.0
        n = np.linalg.norm(d)
        dirs.append(d / n if n > 1e-6 else R[:, col])
    return dirs


def along_street_starts(T_start: np.ndarray, cfg: ModelEdgesConfig) -> list[np.ndarray]:
    """Start poses: T_start and, with search_m > 0, shifts along the camera's horizontal forward (and with
    search_lateral sideways) direction, the weakly constrained ones in a street canyon; nearest first."""
    if cfg.search_m <= 0 or cfg.search_steps < 1:
        return [T_start.copy()]
    dirs = horizontal_axes(T_start)
    steps = np.linspace(-cfg.search_m, cfg.search_m, 2 * cfg.search_steps + 1)
    out = []
    for a in steps:
        for b in (steps if cfg.search_lateral else [0.0]):
            T = T_start.copy()
            T[:3, 3] += a * dirs[0] + b * dirs[1]
            out.append(T)
    out.sort(key=lambda T: np.linalg.norm(T[:3, 3] - T_start[:3, 3]))
    return out


class EdgeSearch:
    """The search of one frame over the image's edge ``levels`` (finest first), with a weak prior at T_prior.
    vc re-renders the model (None: never); counts of iterations, renders and hops are kept."""

    def __init__(self, cfg: ModelEdgesConfig, levels: list[EdgeLevel], T_prior: np.ndarray, vc,
                 render_cam: CameraModel, full_width: int, has_mask: bool, coarse_kinds: tuple[str, ...]):
        self.cfg, self.levels, self.T_prior, self.vc = cfg, levels, T_prior, vc
        self.render_cam, self.full_width, self.has_mask = render_cam, full_width, has_mask
        self.coarse_kinds = coarse_kinds
        self.order = list(range(len(levels) - 1, -1, -1))  # coarsest first
        self.n_iterations = self.n_start_renders = self.n_hops = self.n_rerenders = 0
        self.rerender_seconds = 0.0

    # ---------------------------------------------------------------------------------------- one level
    def edges_for(self, lv: int, sets: EdgeSets) -> ModelEdges:
        fine, coarse, sil = sets
        me = sil if is_mask_only_level(lv, self.cfg, self.has_mask) else (coarse if lv > 0 else fine)
        return me if len(me.xyz) >= self.cfg.min_points else fine

    def lm(self, T: np.ndarray, me: ModelEdges, lv: int, max_it: int | None = None) -> tuple[np.ndarray, float, int]:
        """Levenberg-Marquardt on level lv (re-associating every evaluation): (T, cost, iterations)."""
        cfg, lvl, T_prior = self.cfg, self.levels[lv], self.T_prior
        bins = bins_for(me.theta, cfg.n_orientation_bins)
        k, trunc = cfg.loss_scale_px, cfg.dt_truncate_px
        rw = cfg.reverse_weight if (lv > 0 or cfg.reverse_on_finest) else 0.0
        a = associate(T, me, lvl, trunc, bins, True, rw)
        cost = level_cost(a, cfg, k, trunc) + prior_terms(T, T_prior, cfg)[2]
        lam = 1e-3
        it = 0
        n_max = max_it or (cfg.iterations if lv == 0 else cfg.coarse_iterations)
        while it < n_max:
            it += 1
            w = np.where(a.valid, a.w * robust_weight(a.r, cfg.loss, k), 0.0)
            J = a.J[a.valid]
            wv = w[a.valid]
            Hp, gp, _ = prior_terms(T, T_prior, cfg)
            Hn = J.T @ (wv[:, None] * J) + Hp
            gn = J.T @ (wv * a.r[a.valid]) + gp
            accepted = False
            delta = np.zeros(6)
            for _ in range(6):
                try:
                    delta = -np.linalg.solve(Hn + lam * np.diag(np.diag(Hn)), gn)
                except np.linalg.LinAlgError:
                    lam *= 10
                    continue
                Tn = T @ se3_exp(delta)
                an = associate(Tn, me, lvl, trunc, bins, True, rw)
                cn = level_cost(an, cfg, k, trunc) + prior_terms(Tn, T_prior, cfg)[2]
                if cn <= cost:
                    T, a, cost = Tn, an, cn
                    lam = max(lam / 3, 1e-7)
                    accepted = True
                    break
                lam *= 4
            if not accepted or (np.linalg.norm(delta[:3]) < cfg.convergence_rad
                                and np.linalg.norm(delta[3:]) < cfg.convergence_m * (2 ** lv)):
                break
        return T, cost, it

    def refine(self, T: np.ndarray, lvs: list[int], sets: EdgeSets, trace: list | None = None,
               max_it: int | None = None) -> tuple[np.ndarray, float]:
        """T through the levels lvs (in that order); the last level's cost."""
        cost = np.inf
        for lv in lvs:
            T, cost, it = self.lm(T, self.edges_for(lv, sets), lv, max_it)
            self.n_iterations += it
            if trace is not None:
                trace.append((lv, T.copy()))
        return T, cost

    def sets_at(self, T: np.ndarray, factor: float = 1.0) -> EdgeSets:
        """The edge samples of a render at T (render_cam scaled by factor < 1)."""
        cam = self.render_cam.scaled(factor) if factor < 1 else self.render_cam
        return RenderEdges(self.vc.render(cam, T), self.cfg, self.full_width).sets(self.coarse_kinds)

    # ---------------------------------------------------------------------------------------- the search
    def coarse_to_fine(self, starts: list[np.ndarray], T_start: np.ndarray, sets_start: EdgeSets) -> list[Candidate]:
        """Every start through the coarsest two levels, then the best search_keep through the rest; starts
        that end at the same pose are merged.  With start_renders each start sees the model from its own
        pose (half-width render), and the survivors are rendered afresh at full width before the finest
        level, so that their finest costs compare like with like.  Sorted by cost."""
        cfg = self.cfg
        per_start = cfg.start_renders and self.vc is not None and len(starts) > 1

        def own_sets(T, factor):
            if not per_start or np.array_equal(T, T_start):
                return sets_start
            self.n_start_renders += 1
            return self.sets_at(T, factor)

        cands = [Candidate(np.inf, Ts, [(-1, Ts.copy())], own_sets(Ts, 0.5)) for Ts in starts]
        for j, lv in enumerate(self.order):
            if lv == 0 and j > 0 and per_start:
                for c in cands:
                    c.sets = own_sets(c.T, 1.0)
            nxt: list[Candidate] = []
            for c in cands:
                Tn, cn = self.refine(c.T, [lv], c.sets, c.trace)
                if not any(np.linalg.norm(Tn[:3, 3] - q.T[:3, 3]) < 0.05 * 2**lv for q in nxt):
                    nxt.append(Candidate(cn, Tn, c.trace, c.sets))
            cands = sorted(nxt, key=lambda c: c.cost)
            if j >= 1:
                cands = cands[:max(1, cfg.search_keep)]
        return cands

    def add_local(self, cands: list[Candidate], local: list[tuple[np.ndarray, EdgeSets]]) -> list[Candidate]:
        """cands plus each (pose, samples) of local refined on the finest level alone; sorted by cost."""
        for T0, sets in local:
            tr = [(-1, T0.copy())]
            T_l, c_l = self.refine(T0.copy(), self.order[-1:], sets, tr)
            cands.append(Candidate(c_l, T_l, tr, sets))
        cands.sort(key=lambda c: c.cost)
        return cands

    def hop(self, best: Candidate, cands: list[Candidate], enabled: bool = True) -> tuple[Candidate, list[Candidate]]:
        """Basin hopping on the finest level: restarts shifted along the camera axes from the best pose (the
        sideways and vertical ones turning to keep the point hop_pivot_m ahead in view); a lower cost wins.
        Returns the best and every candidate seen (sorted by cost); enabled False: no hops."""
        cfg = self.cfg
        for _ in range(cfg.hop_rounds if cfg.hop_m > 0 and enabled else 0):
            improved = False
            for ax in range(3):
                for sgn in (-1.0, 1.0):
                    v = np.zeros(3)
                    v[ax] = sgn * cfg.hop_m
                    w = np.zeros(3)
                    if cfg.hop_pivot_m > 0:
                        w = np.array([v[1], -v[0], 0.0]) / cfg.hop_pivot_m
                    tr = list(best.trace)
                    Tn, cn = self.refine(best.T @ se3_exp(np.r_[w, v]), self.order[-1:], best.sets, tr,
                                         cfg.hop_iterations)
                    self.n_hops += 1
                    if cn < best.cost and np.linalg.norm(Tn[:3, 3] - best.T[:3, 3]) > 0.05:
                        cands.append(Candidate(best.cost, best.T, best.trace))
                        best = Candidate(cn, Tn, tr, best.sets)
                        improved = True
                    else:
                        cands.append(Candidate(cn, Tn, tr))
            if not improved:
                break
        cands.sort(key=lambda c: c.cost)
        return best, cands

    def rivals(self, best: Candidate, cands: list[Candidate]) -> list[np.ndarray]:
        """Tangent offsets from the best pose of the distinct candidates whose cost is within rival_cost_ratio
        of the best one's (repetitive facades, a street that looks alike along its length)."""
        return [se3_log(inv_T(best.T) @ c.T) for c in cands[1:]
                if c.cost <= self.cfg.rival_cost_ratio * best.cost
                and np.linalg.norm(c.T[:3, 3] - best.T[:3, 3]) > 0.2]

    def probe(self, best: Candidate) -> list[Candidate]:
        """The best pose shifted by 1..probe_steps times probe_m ahead and behind along the camera's horizontal
        forward axis (the weakly observed direction in a street), each refined on the finest level with the
        best's samples: where a probe stays in a basin of its own, its cost says how much the image tells the
        two apart."""
        cfg = self.cfg
        if cfg.probe_m <= 0 or best.sets is None:
            return []
        fwd = horizontal_axes(best.T)[0]
        out = []
        for sgn in np.r_[-np.arange(1, cfg.probe_steps + 1), np.arange(1, cfg.probe_steps + 1)]:
            T0 = best.T.copy()
            T0[:3, 3] += sgn * cfg.probe_m * fwd
            T, cost = self.refine(T0, self.order[-1:], best.sets, None, cfg.probe_iterations)
            out.append(Candidate(cost, T))
        return out

    def refine_at_fresh_render(self, best: Candidate) -> tuple[Candidate, ModelEdges]:
        """The best pose refined on the finest level at a render from itself (rerenders times: fresh
        visibility); returns it and the finest samples the final residuals use."""
        me_fine = best.sets[0] if best.sets is not None else None
        for _ in range(self.cfg.rerenders if self.vc is not None else 0):
            t0 = time.perf_counter()
            sets = self.sets_at(best.T)
            self.n_rerenders += 1
            self.rerender_seconds += time.perf_counter() - t0
            me_fine = sets[0]
            T, cost = self.refine(best.T, self.order[-1:], sets, best.trace)
            best = Candidate(cost, T, best.trace, sets)
        assert me_fine is not None
        return best, me_fine
