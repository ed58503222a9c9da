"""The batch smoother's fast path: the same factor graph, linearised vectorised in numpy and solved as a
block-tridiagonal sparse system.

Why: GTSAM's Python ``CustomFactor`` copies the optimizer's whole ``Values`` into Python on every call,
so a graph of N custom motion factors costs O(N^2) per iteration (2,000 frames: seconds per iteration;
10,000: minutes).  The states form a chain (each motion factor links neighbours, every other factor is
unary), so the normal matrix is block tridiagonal: Levenberg-Marquardt steps are one banded sparse
solve and the marginal covariances follow from one backward recursion (as in an RTS smoother).
The model, the robust kernels and the Jacobians are those of the GTSAM graph (tests compare both).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.linalg.lapack import dposv

from fusionloc.fusion.common import Timeline, convex_kernels, gnss_of, has_cauchy, initial_states, map_fixes_of
from fusionloc.fusion.config import FusionConfig, RobustConfig
from fusionloc.geometry import inv_T, se3_exp, se3_log, skew
from fusionloc.measurements import (
    GNSS,
    MAP_FIX,
    STATE_DIM,
    NonHolonomic,
    State,
    StatePrior,
    Upright,
    motion_covariance,
)

D = STATE_DIM


# ------------------------------------------- batched SE(3) in GTSAM's [rot, trans] order (from fusionloc.geometry)
_hat = skew


def adjoint(T):
    """Ad_T for [rot, trans] twists: [[R, 0], [t^ R, R]]."""
    R, t = T[..., :3, :3], T[..., :3, 3]
    A = np.zeros(T.shape[:-2] + (6, 6))
    A[..., :3, :3] = R
    A[..., 3:, 3:] = R
    A[..., 3:, :3] = _hat(t) @ R
    return A


def ad(xi):
    A = np.zeros(xi.shape[:-1] + (6, 6))
    W = _hat(xi[..., :3])
    A[..., :3, :3] = W
    A[..., 3:, 3:] = W
    A[..., 3:, :3] = _hat(xi[..., 3:])
    return A


def jr_inv(xi):
    """Inverse right Jacobian of SE(3): Log(Exp(xi) Exp(d)) = xi + Jr^-1(xi) d + O(d^2).
    Bernoulli series; ad^n carries |omega|^(n-1), so it converges fast for per-step rotations."""
    a = ad(xi)
    a2 = a @ a
    a4 = a2 @ a2
    a6 = a4 @ a2
    return np.eye(6) + 0.5 * a + a2 / 12 - a4 / 720 + a6 / 30240 - a6 @ a2 / 1209600


# ---------------------------------------------------------------- robust kernels (GTSAM's Block reweighting)
def _robust(e_norm, rc: RobustConfig | None):
    """(weight, cost) for whitened residual norms, as GTSAM's Huber/Cauchy M-estimators."""
    if rc is None or rc.kernel == "none":
        return np.ones_like(e_norm), 0.5 * e_norm ** 2
    k = rc.parameter
    if rc.kernel == "huber":
        w = np.where(e_norm <= k, 1.0, k / np.maximum(e_norm, 1e-300))
        return w, np.where(e_norm <= k, 0.5 * e_norm ** 2, k * e_norm - 0.5 * k * k)
    return 1.0 / (1.0 + (e_norm / k) ** 2), 0.5 * k * k * np.log1p((e_norm / k) ** 2)


_Kernels = list[tuple[np.ndarray, RobustConfig | None]]


def _kernel_groups(rcs: list[RobustConfig | None]) -> _Kernels:
    """The measurements (index arrays) that share each M-estimator."""
    keys = [None if rc is None or rc.kernel == "none" else (rc.kernel, rc.parameter) for rc in rcs]
    out: _Kernels = []
    for key in dict.fromkeys(keys):
        sel = np.array([k == key for k in keys], bool)
        out.append((np.flatnonzero(sel), None if key is None else RobustConfig(kernel=key[0], parameter=key[1])))
    return out


def _robust_each(e_norm, groups: _Kernels):
    """(weight, cost) per residual, each with its own measurement's M-estimator."""
    w, c = np.ones_like(e_norm), 0.5 * e_norm ** 2
    for sel, rc in groups:
        w[sel], c[sel] = _robust(e_norm[sel], rc)
    return w, c


class _Problem:
    """Arrays of every factor of a timeline, grouped by type."""

    def __init__(self, tl: Timeline, cfg: FusionConfig, first: State):
        self.M = len(tl.times)
        self.dt = np.diff(tl.times)
        # the motion noise depends on dt only: whiten each distinct dt once
        udt, inv_idx = np.unique(np.round(self.dt, 9), return_inverse=True)
        Q = np.array([motion_covariance(dt, cfg.motion) for dt in udt]).reshape(-1, D, D)
        Q = Q[inv_idx] if self.M > 1 else np.zeros((0, D, D))
        self.Lq = np.linalg.inv(np.linalg.cholesky(Q)) if self.M > 1 else Q  # whitening: Lq e
        self.prior = StatePrior.weak(tl.times[0], first, cfg.motion)
        g_idx, g_z, g_l, g_W, g_rc = [], [], [], [], []
        f_idx, f_Zi, f_C, f_W, f_rc = [], [], [], [], []
        n_idx, n_sig = [], []
        u_idx, u_sig = [], []
        for k, ms in enumerate(tl.measurements):
            for m in ms:
                if m.kind == GNSS:
                    m = gnss_of([m])[0]
                    g_idx.append(k), g_z.append(m.z), g_l.append(m.lever_arm)
                    g_W.append(m.R), g_rc.append(m.robust)
                elif m.kind == MAP_FIX:
                    m = map_fixes_of([m])[0]
                    f_idx.append(k), f_Zi.append(m.Z.inverse().matrix()), f_C.append(m.C.matrix())
                    f_W.append(m.R), f_rc.append(m.robust)
                elif m.kind == NonHolonomic.kind:
                    n_idx.append(k), n_sig.append(m.sigma)
                elif m.kind == Upright.kind:
                    u_idx.append(k), u_sig.append(m.sigma)
                else:
                    raise TypeError(f"the sparse batch solver has no vectorised form of kind '{m.kind}'")
        def whiten(covs, n):
            c = np.array(covs).reshape(-1, n, n)
            return np.linalg.inv(np.linalg.cholesky(c)) if len(c) else c

        self.g = (np.array(g_idx, int), np.array(g_z).reshape(-1, 3), np.array(g_l).reshape(-1, 3),
                  whiten(g_W, 3))
        self.f = (np.array(f_idx, int), np.array(f_Zi).reshape(-1, 4, 4), np.array(f_C).reshape(-1, 4, 4),
                  whiten(f_W, 6))
        self.g_kernels, self.f_kernels = _kernel_groups(g_rc), _kernel_groups(f_rc)
        self.n = (np.array(n_idx, int), np.array(n_sig, float))
        self.u = (np.array(u_idx, int), np.array(u_sig, float).reshape(-1, 3))

    def evaluate(self, T, v, w, jacobians=True):
        """Total cost and (if asked) the normal equations: diag blocks (M,12,12), upper blocks (M-1,12,12),
        gradient (M,12), with robust weights at the current state (IRLS)."""
        M = self.M
        Dg = np.zeros((M, D, D))
        Eu = np.zeros((max(M - 1, 0), D, D))
        gr = np.zeros((M, D))
        cost = 0.0

        def add_unary(idx, rw, Hw, kernels: _Kernels):
            nonlocal cost
            wgt, c = _robust_each(np.linalg.norm(rw, axis=1), kernels)
            cost += float(c.sum())
            if jacobians and len(idx):
                Hs = Hw * np.sqrt(wgt)[:, None, None]
                rs = rw * np.sqrt(wgt)[:, None]
                Ht = np.swapaxes(Hs, 1, 2)
                S = sp.csr_matrix((np.ones(len(idx)), (idx, np.arange(len(idx)))), shape=(M, len(idx)))
                Dg[...] += (S @ (Ht @ Hs).reshape(len(idx), -1)).reshape(M, D, D)
                gr[...] += S @ (Ht @ rs[:, :, None])[:, :, 0]

        # prior on the first state (one factor)
        st0 = State(T[0], v[0], w[0])
        r, H, R = self.prior.linearize(st0)
        L = np.linalg.inv(np.linalg.cholesky(R))
        add_unary(np.array([0]), (L @ r)[None], (L @ H)[None], [])
        # GNSS: r = p + R l - z
        idx, z, lev, W = self.g
        if len(idx):
            Rw, p = T[idx, :3, :3], T[idx, :3, 3]
            r = p + np.einsum("nij,nj->ni", Rw, lev) - z
            H = np.zeros((len(idx), 3, D))
            H[:, :, :3] = -Rw @ _hat(lev)
            H[:, :, 3:6] = Rw
            add_unary(idx, np.einsum("nij,nj->ni", W, r), W @ H, self.g_kernels)
        # map fixes: e = Log(Z^-1 T C), de/dT = Jr^-1(e) Ad(C^-1)
        idx, Zi, C, W = self.f
        if len(idx):
            E = Zi @ T[idx] @ C
            e = se3_log(E)
            H = np.zeros((len(idx), 6, D))
            H[:, :, :6] = jr_inv(e) @ adjoint(inv_T(C))
            add_unary(idx, np.einsum("nij,nj->ni", W, e), W @ H, self.f_kernels)
        # no side slip
        idx, sig = self.n
        if len(idx):
            H = np.zeros((len(idx), 2, D))
            H[:, 0, 7] = H[:, 1, 8] = 1.0 / sig
            add_unary(idx, v[idx, 1:3] / sig[:, None], H, [])
        # level car: r = R' e_z - e_z, dr/dth = skew(R' e_z)
        idx, sig = self.u
        if len(idx):
            u = T[idx, 2, :3]  # rows of R = columns of R': R' e_z
            H = np.zeros((len(idx), 3, D))
            H[:, :, :3] = _hat(u)
            add_unary(idx, (u - [0.0, 0.0, 1.0]) / sig, H / sig[:, :, None], [])
        # constant body twist between neighbours
        if M > 1:
            d = inv_T(T[:-1]) @ T[1:]
            xi = se3_log(d)
            e = np.concatenate([xi - np.concatenate([w[:-1], v[:-1]], 1) * self.dt[:, None],
                                v[1:] - v[:-1], w[1:] - w[:-1]], 1)
            rw = (self.Lq @ e[:, :, None])[:, :, 0]
            cost += 0.5 * float(np.sum(rw * rw))
            if jacobians:
                Jr = jr_inv(xi)
                A = np.zeros((M - 1, D, D))
                B = np.zeros((M - 1, D, D))
                A[:, :6, :6] = -Jr @ adjoint(inv_T(d))
                A[:, 0:3, 9:12] = -self.dt[:, None, None] * np.eye(3)
                A[:, 3:6, 6:9] = -self.dt[:, None, None] * np.eye(3)
                A[:, 6:12, 6:12] = -np.eye(6)
                B[:, :6, :6] = Jr
                B[:, 6:12, 6:12] = np.eye(6)
                Aw, Bw = self.Lq @ A, self.Lq @ B
                At, Bt = np.swapaxes(Aw, 1, 2), np.swapaxes(Bw, 1, 2)
                Dg[:-1] += At @ Aw
                Dg[1:] += Bt @ Bw
                Eu[:] += At @ Bw
                gr[:-1] += (At @ rw[:, :, None])[:, :, 0]
                gr[1:] += (Bt @ rw[:, :, None])[:, :, 0]
        return cost, Dg, Eu, gr


def _solve(Dg, Eu, rhs):
    """Solve the symmetric block-tridiagonal system by block forward elimination and back substitution
    (12x12 blocks; O(M)).  Raises LinAlgError when a pivot block is not positive definite."""
    M = len(Dg)
    b = rhs.reshape(M, D)
    y = np.zeros((M, D))
    G = np.zeros((max(M - 1, 0), D, D))  # S_k^-1 E_k
    rhs_k = np.zeros((D, D + 1))
    for k in range(M):
        if k:
            S = Dg[k] - Eu[k - 1].T @ G[k - 1]
            rhs_k[:, 0] = b[k] - Eu[k - 1].T @ y[k - 1]
        else:
            S = Dg[0]
            rhs_k[:, 0] = b[0]
        if k < M - 1:
            rhs_k[:, 1:] = Eu[k]
        _, sol, info = dposv(S, rhs_k)  # Cholesky solve: one LAPACK call per block
        if info != 0:
            raise np.linalg.LinAlgError("block not positive definite")
        y[k] = sol[:, 0]
        if k < M - 1:
            G[k] = sol[:, 1:]
    x = np.zeros((M, D))
    x[-1] = y[-1]
    for k in range(M - 2, -1, -1):
        x[k] = y[k] - G[k] @ x[k + 1]
    return x.ravel()


def _retract(T, v, w, delta):
    d = delta.reshape(-1, D)
    return T @ se3_exp(d[:, :6]), v + d[:, 6:9], w + d[:, 9:12]


def _marginals(Dg, Eu) -> np.ndarray:
    """Diagonal blocks of the inverse of a block-tridiagonal SPD matrix (forward Schur, backward RTS)."""
    M = len(Dg)
    Sinv = np.zeros((M, D, D))
    S = Dg[0]
    Sinv[0] = np.linalg.inv(S)
    for k in range(1, M):
        S = Dg[k] - Eu[k - 1].T @ Sinv[k - 1] @ Eu[k - 1]
        Sinv[k] = np.linalg.inv(S)
    cov = np.zeros((M, D, D))
    cov[-1] = Sinv[-1]
    for k in range(M - 2, -1, -1):
        G = Sinv[k] @ Eu[k]
        cov[k] = Sinv[k] + G @ cov[k + 1] @ G.T
    return cov


def solve_batch_sparse(tl: Timeline, cfg: FusionConfig, init: list[State] | None = None):
    """Levenberg-Marquardt on the chain; returns (states, pose covariances (M,6,6) or None, iterations)."""
    init = init or initial_states(tl, cfg)
    T = np.array([s.T for s in init])
    v = np.array([s.v for s in init])
    w = np.array([s.w for s in init])
    stages = [tl]
    if has_cauchy(tl) and cfg.lm.huber_warm_start:
        stages = [convex_kernels(tl), tl]
    iters = 0
    for si, stage_tl in enumerate(stages):
        prob = _Problem(stage_tl, cfg, init[0])
        lam = cfg.lm.lambda_initial
        cost, Dg, Eu, gr = prob.evaluate(T, v, w)
        n_it = cfg.lm.warm_start_iterations if si < len(stages) - 1 else cfg.lm.max_iterations
        for _ in range(n_it):
            iters += 1
            improved = False
            while lam < 1e10:
                Dd = Dg.copy()
                idx = np.arange(D)
                Dd[:, idx, idx] += lam * np.maximum(Dg[:, idx, idx], 1e-9)
                try:
                    delta = _solve(Dd, Eu, -gr.ravel())
                except np.linalg.LinAlgError:  # not positive definite
                    lam *= 10
                    continue
                if not np.all(np.isfinite(delta)):
                    lam *= 10
                    continue
                Tn, vn, wn = _retract(T, v, w, delta)
                # with Jacobians: a step is accepted far more often than not, so this saves an evaluation
                cost_n, Dn, En, gn = prob.evaluate(Tn, vn, wn)
                if cost_n < cost:
                    improved = True
                    break
                lam *= 10
            if not improved:
                break
            dec = cost - cost_n
            rel = dec / max(cost, 1e-300)
            T, v, w = Tn, vn, wn
            lam = max(lam / 10, 1e-12)
            cost, Dg, Eu, gr = cost_n, Dn, En, gn
            if rel < cfg.lm.relative_error_tol or dec < cfg.lm.absolute_error_tol:
                break
    cov = _marginals(Dg, Eu)[:, :6, :6] if cfg.covariance else None
    states = [State(T[k], v[k], w[k]) for k in range(len(T))]
    return states, cov, iters
