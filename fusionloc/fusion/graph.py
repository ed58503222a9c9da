"""GTSAM factor graph over (Pose3 T_world_body, Vector3 v_body, Vector3 w_body) per state: batch LM smoother and iSAM2.

The batch smoother uses every measurement for every pose (offline).  iSAM2 is the incremental smoother:
it adds the measurements in time order and, by default (``isam2.report = "lagged"``), reports each state's
estimate as it leaves the fixed-lag window, i.e. using the measurements up to ``lag_s`` after it (what a
vehicle has ``lag_s`` late).  ``report = "causal"`` gives the estimate right after the state's own
measurements (the filtering estimate, as the EKF's); ``"final"`` the estimate at the end of the drive.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, C, V, W, X

from fusionloc.errors import ConfigError
from fusionloc.fusion.common import Timeline, convex_kernels, gnss_of, has_cauchy, initial_states, map_fixes_of
from fusionloc.fusion.config import FusionConfig
from fusionloc.measurements import (
    GNSS,
    ConstantVelocity,
    GaussMarkovBias,
    GnssMeasurement,
    State,
    StateKeys,
    StatePrior,
)

log = logging.getLogger("fusionloc.fusion")

MOUNT_KEY = C(0)


@dataclass
class GraphResult:
    """States at the timeline's times, pose covariances (M,6,6) [rot, trans] or None, the mount estimate."""

    states: list[State]
    cov: np.ndarray | None
    T_body_cam: np.ndarray | None
    T_body_cam_cov: np.ndarray | None = None
    iterations: int = 0
    error: float = float("nan")


def _keys(k: int) -> StateKeys:
    return StateKeys(X(k), V(k), W(k))


def _mount_prior(T_body_cam: np.ndarray, cfg: FusionConfig) -> gtsam.NonlinearFactor:
    s = np.r_[np.full(3, np.deg2rad(cfg.mount_prior_sigma_deg)), np.full(3, cfg.mount_prior_sigma_m)]
    return gtsam.PriorFactorPose3(MOUNT_KEY, gtsam.Pose3(T_body_cam), gtsam.noiseModel.Diagonal.Sigmas(s))


class _BiasChain:
    """The GNSS bias variables B(j), one per fix in time order, chained by Gauss-Markov factors."""

    def __init__(self, cfg: FusionConfig, horizon_s: float | None = None):
        self.tau = cfg.gnss.bias.tau_s
        self.robust = cfg.gnss.bias.robust
        self.horizon = horizon_s  # iSAM2's lag: a bias whose state is older has left the smoother
        self.j = 0
        self.prev: GnssMeasurement | None = None
        self.prev_state_t = -np.inf
        self.last = np.zeros(3)  # the latest bias estimate (iSAM2's guess for the next one)

    def add(self, k: int, t_state: float, m: GnssMeasurement, robust: bool, values: gtsam.Values) -> list:
        key = B(self.j)
        gone = self.horizon is not None and t_state - self.prev_state_t >= self.horizon
        if self.prev is None or gone:
            # after a GNSS gap longer than the lag the chain restarts from the decayed estimate, with the
            # stationary sigma: it claims no more than the process allows
            guess = np.zeros(3) if self.prev is None else np.exp(-(m.t - self.prev.t) / self.tau) * self.last
            out = [GaussMarkovBias.prior(key, m.bias_sigma(), self.robust if robust else None, guess)]
        else:
            gm = GaussMarkovBias(m.t - self.prev.t, self.tau, m.bias_sigma(), self.robust if robust else None)
            out = [gm.factor(B(self.j - 1), key)]
            guess = gm.phi * self.last
        values.insert(key, guess)
        out.append(m.biased_factor(_keys(k), key, robust))
        self.prev, self.prev_state_t, self.j = m, t_state, self.j + 1
        return out

    def keys_added(self, n: int) -> list[int]:
        return [B(i) for i in range(self.j - n, self.j)]


def _unary_factors(tl: Timeline, k: int, calib: bool, robust: bool, bias: _BiasChain | None = None,
                   values: gtsam.Values | None = None) -> list:
    """The factors of state k's measurements; with ``bias`` the GNSS fixes go onto bias variables
    (inserted into ``values``)."""
    out = []
    for m in tl.measurements[k]:
        if bias is not None and m.kind == GNSS:
            out += bias.add(k, float(tl.times[k]), gnss_of([m])[0], robust, values)
            continue
        out += m.factors(_keys(k), calib_key=MOUNT_KEY if calib and m.uses_mount else None, robust=robust)
    return out


def _calibrates_mount(tl: Timeline, cfg: FusionConfig) -> bool:
    """Whether the graph carries the mount variable: asked for, and some measurement uses it."""
    return cfg.self_calibrate_mount and any(m.uses_mount for ms in tl.measurements for m in ms)


def build_graph(tl: Timeline, init: list[State], T_body_cam: np.ndarray, cfg: FusionConfig,
                robust: bool = True, prior_state: State | None = None
                ) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """The graph and initial values (the batch's: GNSS bias states where gnss.bias.estimators has
    'batch'); the weak anchor of the first state sits at ``prior_state`` (default: the initial guess of
    the first state)."""
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    calib = _calibrates_mount(tl, cfg)
    for f in StatePrior.weak(tl.times[0], prior_state or init[0], cfg.motion).factors(_keys(0)):
        graph.add(f)
    bias = _BiasChain(cfg) if "batch" in cfg.gnss.bias.estimators else None
    for k in range(len(tl.times)):
        values.insert(X(k), init[k].pose)
        values.insert(V(k), init[k].v)
        values.insert(W(k), init[k].w)
        if k:
            for f in ConstantVelocity(tl.times[k] - tl.times[k - 1], cfg.motion).factors(_keys(k - 1), _keys(k)):
                graph.add(f)
        for f in _unary_factors(tl, k, calib, robust, bias, values):
            graph.add(f)
    if calib:
        values.insert(MOUNT_KEY, gtsam.Pose3(T_body_cam))
        graph.add(_mount_prior(T_body_cam, cfg))
    return graph, values


def lm_params(cfg: FusionConfig, ordering: gtsam.Ordering | None = None,
              max_iterations: int | None = None) -> gtsam.LevenbergMarquardtParams:
    """The configured Levenberg-Marquardt settings; with ``ordering``, sequential Cholesky in that order
    (along a chain its Bayes net is as sparse as the multifrontal Bayes tree, and cheaper to build)."""
    p = gtsam.LevenbergMarquardtParams()
    p.setMaxIterations(max_iterations or cfg.lm.max_iterations)
    p.setRelativeErrorTol(cfg.lm.relative_error_tol)
    p.setAbsoluteErrorTol(cfg.lm.absolute_error_tol)
    p.setlambdaInitial(cfg.lm.lambda_initial)
    if ordering is not None:
        p.setOrdering(ordering)
        p.setLinearSolverType("SEQUENTIAL_CHOLESKY")
    return p


def _lm(graph, values, cfg: FusionConfig, max_iterations: int | None = None,
        ordering: gtsam.Ordering | None = None) -> tuple[gtsam.Values, int, float]:
    """Levenberg-Marquardt to convergence: (the estimate, its iterations, its error)."""
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, lm_params(cfg, ordering, max_iterations))
    result = opt.optimize()
    return result, int(opt.iterations()), float(graph.error(result))


def _states(values: gtsam.Values, M: int) -> list[State]:
    return [State(values.atPose3(X(k)).matrix(), values.atVector(V(k)), values.atVector(W(k))) for k in range(M)]


def solve_batch(tl: Timeline, T_body_cam: np.ndarray, cfg: FusionConfig,
                init: list[State] | None = None, covariance_of: np.ndarray | None = None) -> GraphResult:
    """Levenberg-Marquardt over the whole drive.  With a redescending kernel (Cauchy) anywhere, a first
    solve with Huber (convex) brings the estimate into the basin where Cauchy rejects outliers safely."""
    init = init or initial_states(tl, cfg)
    anchor = init[0]
    iters = 0
    if has_cauchy(tl) and cfg.lm.huber_warm_start:
        warm_tl = convex_kernels(tl)
        graph, values = build_graph(warm_tl, init, T_body_cam, cfg)
        values, iters, _ = _lm(graph, values, cfg, cfg.lm.warm_start_iterations)
        init = _states(values, len(tl.times))
        if cfg.self_calibrate_mount and values.exists(MOUNT_KEY):
            T_body_cam_init = values.atPose3(MOUNT_KEY).matrix()
        else:
            T_body_cam_init = T_body_cam
    else:
        T_body_cam_init = T_body_cam
    graph, values = build_graph(tl, init, T_body_cam, cfg, prior_state=anchor)
    if values.exists(MOUNT_KEY):
        values.update(MOUNT_KEY, gtsam.Pose3(T_body_cam_init))
    result, it2, err = _lm(graph, values, cfg)
    states = _states(result, len(tl.times))
    cov = None
    if cfg.covariance:
        which = np.arange(len(tl.times)) if covariance_of is None else np.asarray(covariance_of)
        marg = gtsam.Marginals(graph, result)
        cov = np.full((len(tl.times), 6, 6), np.nan)
        for k in np.unique(which):
            cov[k] = marg.marginalCovariance(X(int(k)))
    mount = mount_cov = None
    if result.exists(MOUNT_KEY):
        mount = result.atPose3(MOUNT_KEY).matrix()
        if cfg.covariance:
            mount_cov = marg.marginalCovariance(MOUNT_KEY)
    return GraphResult(states, cov, mount, mount_cov, iters + it2, err)


def run_isam2(tl: Timeline, cfg: FusionConfig, causal_init, step, estimate, can_marginalise: bool = True,
              updated=None) -> tuple[list[State], np.ndarray, object, bool]:
    """The incremental smoother's loop, shared by both iSAM2 solvers: one update per state in time order,
    from the state ``causal_init`` (a CausalInitializer) starts at (before it, its GNSS-only fallback), each
    state's guess the motion model's prediction or its map fix; what is reported follows ``cfg.isam2.report``
    (see the module doc).  The solver supplies the graph:

    - ``step(k, ms, guess, prior)``: (graph, values, keys) of state k's new factors and variables, where
      ``prior`` is the StatePrior of the first state (None later) and ``keys`` the variables to time-stamp;
    - ``estimate(isam, j)``: state j's current estimate;
    - ``updated(isam)``: called after each state's updates (e.g. to read back a new variable);
    - ``can_marginalise``: False where the smoother must keep every state (a variable shared by all).

    Returns (states, pose covariances (M,6,6), the smoother, whether it started)."""
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(cfg.isam2.relinearize_threshold)
    params.relinearizeSkip = cfg.isam2.relinearize_skip
    M = len(tl.times)
    states: list[State] = [None] * M
    cov = np.full((M, 6, 6), np.nan)
    report = cfg.isam2.report
    lag = cfg.isam2.lag_s
    # 'final' needs every state at the end of the drive, so nothing may be marginalised on the way
    lagged = lag is not None and can_marginalise and report != "final"
    if report == "lagged" and not lagged:
        report = "final"  # the whole drive stays in the smoother: the lag is the drive
    isam = gtsam.IncrementalFixedLagSmoother(lag, params) if lagged else gtsam.ISAM2(params)
    want_cov = np.zeros(M, bool)
    want_cov[tl.frame_state] = True
    started = False
    prev = None
    pending: list[int] = []  # states in the smoother not reported yet (lagged / final)

    def take(j: int) -> None:
        states[j] = estimate(isam, j)
        if cfg.covariance and want_cov[j]:
            cov[j] = isam.marginalCovariance(X(j))

    for k in range(M):
        ms = tl.measurements[k]
        if not started:
            s0 = causal_init.feed(tl.times[k], ms)
            if s0 is None:
                states[k], cov[k] = causal_init.fallback(tl.times[k])
                continue
            started = True
            prior, guess = StatePrior(tl.times[k], s0, causal_init.prior_cov()), s0
        else:
            prior = None
            guess, _, _ = ConstantVelocity(tl.times[k] - tl.times[k - 1], cfg.motion).predict(prev)
            fix = next(iter(map_fixes_of(ms)), None)
            if fix is not None:  # a map fix is a far better starting point than the prediction
                guess = State(fix.body_pose(), guess.v, guess.w)
        graph, values, keys = step(k, ms, guess, prior)
        if lagged:
            isam.update(graph, values, {key: tl.times[k] for key in keys})
        else:
            isam.update(graph, values)
        for _ in range(cfg.isam2.extra_updates):
            isam.update()
        if updated is not None:
            updated(isam)
        prev = estimate(isam, k)
        if report == "causal":
            states[k] = prev
            if cfg.covariance and want_cov[k]:
                cov[k] = isam.marginalCovariance(X(k))
            continue
        pending.append(k)
        if report == "lagged":
            # the next update marginalises the states older than its time - lag: report them now, with the
            # measurements up to (almost) lag after them
            t_next = tl.times[k + 1] if k + 1 < M else np.inf
            while pending and tl.times[pending[0]] < t_next - lag:
                take(pending.pop(0))
    for j in pending:  # the end of the drive (or every state, for "final")
        take(j)
    return states, cov, isam, started


def solve_isam2(tl: Timeline, T_body_cam: np.ndarray, cfg: FusionConfig, causal_init) -> GraphResult:
    """Incremental smoothing on the custom factors (``run_isam2``'s loop), with the GNSS bias chain where
    gnss.bias.estimators has 'isam2' and the mount variable where it is calibrated.
    ``isam2.solver = "compiled"`` runs ``compiled.solve_isam2_compiled`` instead."""
    if cfg.isam2.solver == "compiled":
        if _calibrates_mount(tl, cfg):
            raise ConfigError("fusion.isam2.solver = 'compiled' cannot self-calibrate the mount; use 'custom'")
        from fusionloc.fusion.compiled import solve_isam2_compiled  # compiled imports this module

        return solve_isam2_compiled(tl, cfg, causal_init)
    calib = _calibrates_mount(tl, cfg)
    lag = cfg.isam2.lag_s
    lagged = lag is not None and not calib and cfg.isam2.report != "final"
    bias = _BiasChain(cfg, lag if lagged else None) if "isam2" in cfg.gnss.bias.estimators else None
    new_bias: list[int] = []

    def step(k: int, ms: list, guess: State, prior: StatePrior | None):
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        if prior is not None:
            for f in prior.factors(_keys(k)):
                graph.add(f)
            if calib:
                values.insert(MOUNT_KEY, gtsam.Pose3(T_body_cam))
                graph.add(_mount_prior(T_body_cam, cfg))
        else:
            for f in ConstantVelocity(tl.times[k] - tl.times[k - 1], cfg.motion).factors(_keys(k - 1), _keys(k)):
                graph.add(f)
        j0 = bias.j if bias is not None else 0
        for f in _unary_factors(tl, k, calib, True, bias, values):
            graph.add(f)
        values.insert(X(k), guess.pose)
        values.insert(V(k), guess.v)
        values.insert(W(k), guess.w)
        new_bias[:] = bias.keys_added(bias.j - j0) if bias is not None else []
        return graph, values, [X(k), V(k), W(k), *new_bias]

    def updated(isam) -> None:
        if new_bias:
            bias.last = isam.calculateEstimateVector(new_bias[-1])

    def estimate(isam, j: int) -> State:
        return State(isam.calculateEstimatePose3(X(j)).matrix(), isam.calculateEstimateVector(V(j)),
                     isam.calculateEstimateVector(W(j)))

    states, cov, isam, started = run_isam2(tl, cfg, causal_init, step, estimate, not calib, updated)
    mount = isam.calculateEstimatePose3(MOUNT_KEY).matrix() if calib and started else None
    return GraphResult(states, cov if cfg.covariance else None, mount)
