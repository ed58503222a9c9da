"""The batch smoother on GTSAM's compiled factors only, for drives of any length.

Per state: Pose3 ``X(k)`` = T_world_body and Vector6 ``V(k)`` = the body twist [w_body, v_body] (GTSAM's
Pose3 tangent order).  The terms, each one compiled factor:

- motion: ``WnoaMotionFactorPose3``, the white-noise-on-acceleration prior on SE(3) (Anderson & Barfoot):
  pose error Log(T_i^-1 T_j) - dt twist_i as in ``measurements.ConstantVelocity``, the same covariance
  (``motion_covariance``, spectral densities per body axis, inflated over long gaps); its twist error is
  Jr^-1(xi) twist_j - twist_i where ours is twist_j - twist_i (equal when the twist is constant);
- GNSS: ``GPSFactorArm`` (white noise: no bias states, as the sparse solver; ``lm.gnss_correlation``
  scales it for the multipath's autocorrelation);
- map fixes: ``PriorFactorPose3`` on the body pose (``MapFixMeasurement.factors``, the mount fixed);
- no side slip: ``PriorFactorVector`` on the twist's v_y, v_z;
- upright: ``AttitudeFactorPose3`` (body up = world up).  Its 2-d error lies in the world's horizontal
  plane, so the body's roll and pitch sigmas are turned into world axes by each state's yaw in the
  initial guess; its cost falls again past 90 degrees of tilt (the initial guess is level).

Why: a Python ``CustomFactor`` costs 50-100x a compiled factor per linearisation and copies the Values on
every call, which made the custom-factor graph grow with the square of the drive.
"""

from __future__ import annotations

import threading

import gtsam
import numpy as np
from gtsam.symbol_shorthand import V, W, X

from fusionloc.errors import ConfigError
from fusionloc.fusion.common import Timeline, convex_kernels, has_cauchy, initial_states
from fusionloc.fusion.config import FusionConfig, MotionModelConfig
from fusionloc.fusion.graph import GraphResult, _lm, lm_params, run_isam2
from fusionloc.measurements import (
    GNSS,
    MAP_FIX,
    GnssMeasurement,
    MapFixMeasurement,
    NonHolonomic,
    State,
    StateKeys,
    StatePrior,
    Upright,
)
from fusionloc.measurements.compass import COMPASS
from fusionloc.measurements.motion import _MIN_DT

_UP = gtsam.Unit3(np.array([0.0, 0.0, 1.0]))
# GTSAM's tangent basis of the Unit3 (0, 0, 1): the factor's error is _UP_BASIS' (R e_z)
_UP_BASIS = _UP.basis()[:2]
_ZERO6 = np.zeros(6)
_FREE = 1e4  # sigma of a component a pseudo-measurement leaves free
# the Huber warm start only has to bring the estimate well inside Cauchy's basin (a fraction of a map fix's
# sigma): it stops once no position moves by more than this in an iteration (a local test, since the cost's
# relative change hides one stretch still moving)
_WARM_START_MOVE_M = 0.05
# GTSAM's elimination and its Bayes tree recurse once per variable along a chain: a day-long drive overflows
# the main thread's stack (a segmentation fault), so the solve runs in a thread with room for millions of states
_STACK_BYTES = 1 << 30


def wnoa_psd(dt: float, cfg: MotionModelConfig) -> np.ndarray:
    """The 6 spectral densities [rot, trans] of the motion factor over dt: ``motion_covariance``'s,
    with its inflation of long gaps."""
    inflate = max(1.0, max(float(dt), _MIN_DT) / cfg.max_dt)
    qa = (cfg.accel_sigma * np.asarray(cfg.accel_axis_scale)) ** 2
    qw = (np.deg2rad(cfg.angular_accel_sigma_deg) * np.asarray(cfg.angular_axis_scale)) ** 2
    return np.r_[qw, qa] * inflate


def upright_noise(sigma: np.ndarray, yaw: float) -> gtsam.noiseModel.Base:
    """The upright noise in the factor's tangent basis: R e_z ~ Rz(yaw) (pitch, -roll, 1), so the body's
    (pitch, roll) covariance turns by the yaw into the world plane."""
    c, s = np.cos(yaw), np.sin(yaw)
    Rz = np.array([[c, -s], [s, c]])
    cov = _UP_BASIS.T @ Rz @ np.diag(np.asarray(sigma[:2], float) ** 2) @ Rz.T @ _UP_BASIS
    return gtsam.noiseModel.Gaussian.Covariance(cov)


def _twist(s: State) -> np.ndarray:
    return np.concatenate([s.w, s.v])


def _state_values(states: list[State]) -> gtsam.Values:
    values = gtsam.Values()
    for k, s in enumerate(states):
        values.insert(X(k), gtsam.Pose3(s.T))
        values.insert(V(k), _twist(s))
    return values


def prior_factors(k: int, prior: StatePrior) -> list[gtsam.NonlinearFactor]:
    """A state prior on X(k) and the twist V(k) (its pose-twist cross terms dropped)."""
    R = prior.R
    twist_cov = np.zeros((6, 6))
    twist_cov[:3, :3], twist_cov[3:, 3:] = R[9:, 9:], R[6:9, 6:9]
    return [gtsam.PriorFactorPose3(X(k), prior.state.pose, gtsam.noiseModel.Gaussian.Covariance(R[:6, :6])),
            gtsam.PriorFactorVector(V(k), _twist(prior.state), gtsam.noiseModel.Gaussian.Covariance(twist_cov))]


class MotionFactors:
    """``WnoaMotionFactorPose3`` between states k-1 and k, one spectral density per distinct dt."""

    def __init__(self, cfg: MotionModelConfig):
        self.cfg = cfg
        self.psd: dict[float, np.ndarray] = {}

    def psd_of(self, dt: float) -> np.ndarray:
        """The spectral densities over dt (s), computed once per dt rounded to a nanosecond."""
        dt = round(dt, 9)
        q = self.psd.get(dt)
        if q is None:
            q = self.psd[dt] = wnoa_psd(dt, self.cfg)
        return q

    def factor(self, k: int, t_prev: float, t: float) -> gtsam.NonlinearFactor:
        return gtsam.WnoaMotionFactorPose3(gtsam.StateData(X(k - 1), V(k - 1), t_prev),
                                           gtsam.StateData(X(k), V(k), t), self.psd_of(t - t_prev))


class PseudoFactors:
    """The compiled factors of a state's pseudo-measurements (no side slip, upright), their noise models
    shared (the upright's with the yaw of the state's guess rounded to a degree); GNSS and map fixes are
    left to the caller."""

    def __init__(self):
        self.noises: dict = {}

    def factors(self, k: int, ms: list, guess: State | None = None, yaw_deg: int | None = None
                ) -> list[gtsam.NonlinearFactor]:
        """``guess``: the state's initial guess, or ``yaw_deg`` its yaw rounded to a degree."""
        out = []
        for m in ms:
            if m.kind == NonHolonomic.kind:
                key = ("nhc", m.sigma)
                if key not in self.noises:
                    self.noises[key] = gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(4, _FREE), m.sigma, m.sigma])
                out.append(gtsam.PriorFactorVector(V(k), _ZERO6, self.noises[key]))
            elif m.kind == Upright.kind:
                if yaw_deg is None:
                    yaw_deg = int(np.round(np.degrees(np.arctan2(guess.T[1, 0], guess.T[0, 0]))))
                key = ("up", tuple(m.sigma[:2]), yaw_deg)
                if key not in self.noises:
                    self.noises[key] = upright_noise(m.sigma, np.radians(yaw_deg))
                out.append(gtsam.AttitudeFactorPose3(X(k), _UP, self.noises[key], _UP))
            elif m.kind == COMPASS:  # GTSAM's own attitude factor, on the pose alone
                out.extend(m.factors(StateKeys(X(k), V(k), W(k))))
            elif m.kind not in (GNSS, MAP_FIX):
                raise ConfigError(f"the compiled solvers have no compiled factor for measurements of kind "
                                  f"'{m.kind}'; use fusion.lm.solver = 'gtsam' / fusion.isam2.solver = 'custom'")
        return out


def fix_factors(k: int, ms: list, robust: bool = True) -> list[gtsam.NonlinearFactor]:
    """The compiled factors of state k's GNSS fixes (white noise) and map fixes (the mount fixed)."""
    keys = StateKeys(X(k), V(k), W(k))  # W is never used: GNSS and map fixes act on the pose alone
    return [f for m in ms if m.kind in (GNSS, MAP_FIX) for f in m.factors(keys, robust=robust)]


class FixFactors:
    """The compiled factors of GNSS fixes and map fixes as ``fix_factors`` builds them, for a whole drive:
    the M-estimators and the GNSS noise models shared, the mount's inverse and adjoint computed once, since a
    drive's graph holds a GNSS fix and a map fix for nearly every state."""

    def __init__(self):
        self.kernels: dict = {}
        self.gnss_noises: dict = {}
        self.mounts: dict = {}

    def _kernel(self, robust) -> gtsam.noiseModel.mEstimator.Base | None:
        if robust is None or robust.kernel == "none":
            return None
        key = (robust.kernel, float(robust.parameter))
        if key not in self.kernels:
            mest = gtsam.noiseModel.mEstimator
            self.kernels[key] = (mest.Huber if robust.kernel == "huber" else mest.Cauchy).Create(robust.parameter)
        return self.kernels[key]

    def _noise(self, cov: np.ndarray, robust) -> gtsam.noiseModel.Base:
        base = gtsam.noiseModel.Gaussian.Covariance(cov)
        est = self._kernel(robust)
        return base if est is None else gtsam.noiseModel.Robust.Create(est, base)

    def factor(self, k: int, m, robust: bool = True) -> gtsam.NonlinearFactor:
        kernel = m.robust if robust else None
        if type(m) is GnssMeasurement:
            key = (m.R.tobytes(), None if kernel is None else (kernel.kernel, float(kernel.parameter)))
            noise = self.gnss_noises.get(key)
            if noise is None:
                noise = self.gnss_noises[key] = self._noise(m.R, kernel)
            return gtsam.GPSFactorArm(X(k), m.z, m.lever_arm, noise)
        if type(m) is MapFixMeasurement:  # MapFixMeasurement.factors' prior on the body pose, the mount fixed
            mount = self.mounts.get(id(m.C))
            if mount is None or mount[0] is not m.C:
                mount = self.mounts[id(m.C)] = (m.C, m.C.inverse(), m.C.AdjointMap())
            _, C_inv, Ad = mount
            return gtsam.PriorFactorPose3(X(k), m.Z.compose(C_inv), self._noise(Ad @ m.R @ Ad.T, kernel))
        (f,) = fix_factors(k, [m], robust)
        return f


def chain_ordering(M: int) -> gtsam.Ordering:
    """The elimination order along the drive, X(k) then V(k) for k = 0..M-1: the graph is a chain, so this
    order has no fill beyond the neighbouring state, and no ordering needs computing per solve."""
    order = gtsam.Ordering()
    for k in range(M):
        order.push_back(X(k))
        order.push_back(V(k))
    return order


def _states(values: gtsam.Values, M: int) -> list[State]:
    """The M states of ``values``, read in bulk (``gtsam.utilities``: one call for all poses, one for all twists,
    each in key order)."""
    rows = gtsam.utilities.extractPose3(values)  # (M, 12): the rotation's rows, then the translation
    twists = gtsam.utilities.extractVectors(values, "v")
    if len(rows) != M or len(twists) != M:
        raise ValueError(f"CompiledBatch: expected {M} states, the values hold {len(rows)} poses, {len(twists)} twists")
    T = np.zeros((M, 4, 4))
    T[:, :3, :3] = rows[:, :9].reshape(M, 3, 3)
    T[:, :3, 3] = rows[:, 9:]
    T[:, 3, 3] = 1.0
    if M and not np.allclose(T[0], values.atPose3(X(0)).matrix()):  # guards the layout of extractPose3's rows
        raise ValueError("CompiledBatch: gtsam.utilities.extractPose3 has another row layout")
    return [State(T[k], twists[k, 3:].copy(), twists[k, :3].copy()) for k in range(M)]


def _with_deep_stack(fn, *args):
    """``fn(*args)`` in a thread with a _STACK_BYTES stack, its exception raised here."""
    out: dict = {}

    def run():
        try:
            out["value"] = fn(*args)
        except BaseException as e:  # handed to the caller as it is
            out["error"] = e

    previous = threading.stack_size(_STACK_BYTES)
    try:
        thread = threading.Thread(target=run, name="fusionloc-compiled-batch")
        thread.start()
    finally:
        threading.stack_size(previous)
    thread.join()
    if "error" in out:
        raise out["error"]
    return out["value"]


def _warm_start(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, cfg: FusionConfig,
                ordering: gtsam.Ordering | None = None) -> tuple[gtsam.Values, int]:
    """Levenberg-Marquardt iterations (at most ``lm.warm_start_iterations``) until no position moves by more
    than _WARM_START_MOVE_M in one: each iteration on a long drive costs a linearisation and an elimination."""
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, lm_params(cfg, ordering))
    before = gtsam.utilities.extractPose3(values)[:, 9:]
    for _ in range(cfg.lm.warm_start_iterations):
        opt.iterate()
        now = gtsam.utilities.extractPose3(opt.values())[:, 9:]
        if np.max(np.linalg.norm(now - before, axis=1), initial=0.0) < _WARM_START_MOVE_M:
            break
        before = now
    return opt.values(), int(opt.iterations())


class CompiledBatch:
    """The batch smoother of one timeline's states: the chain (anchor, motion, pseudo-measurements) is built
    once; ``solve`` adds the GNSS and map fixes of a timeline with the same states (e.g. the variance
    components' rescaled one) and starts from the previous solve's estimate (without the Huber warm start:
    that estimate is in the robust kernels' basin already).

    ``warm_estimate``: the first solve stops after the Huber warm start and gives its estimate and marginals
    (``converged`` stays False), for the variance components to scale the noise before the one Cauchy solve:
    the median residual ratios they take ignore the outliers where Huber and Cauchy differ, and each
    Levenberg-Marquardt iteration on a long drive costs a linearisation and an elimination of all of it."""

    def __init__(self, tl: Timeline, cfg: FusionConfig, init: list[State] | None = None,
                 warm_estimate: bool = False):
        self.cfg = cfg
        self.times = tl.times
        init = init or initial_states(tl, cfg)
        M = len(init)
        self.chain = gtsam.NonlinearFactorGraph()
        for f in prior_factors(0, StatePrior.weak(tl.times[0], init[0], cfg.motion)):
            self.chain.add(f)
        t = np.asarray(tl.times, float).tolist()
        motion = MotionFactors(cfg.motion)
        # each state's StateData serves the motion factors on both sides of it
        ends = [gtsam.StateData(X(k), V(k), t_k) for k, t_k in enumerate(t)]
        add = self.chain.add
        for k, dt in enumerate(np.diff(t).tolist(), start=1):
            add(gtsam.WnoaMotionFactorPose3(ends[k - 1], ends[k], motion.psd_of(dt)))
        poses = np.array([s.T for s in init])
        yaw_deg = np.round(np.degrees(np.arctan2(poses[:, 1, 0], poses[:, 0, 0]))).astype(int).tolist()
        pseudo = PseudoFactors()
        for k, ms in enumerate(tl.measurements):
            for f in pseudo.factors(k, ms, yaw_deg=yaw_deg[k]):
                self.chain.add(f)
        self.values = _state_values(init)
        self.ordering = chain_ordering(M)
        self.fixes = FixFactors()
        self.solved = False
        self.warm_estimate = warm_estimate
        self.converged = False  # whether the latest solve ran Levenberg-Marquardt to convergence

    def graph(self, tl: Timeline, robust: bool = True) -> gtsam.NonlinearFactorGraph:
        """The chain with ``tl``'s GNSS fixes and map fixes."""
        if len(tl.times) != len(self.times):
            raise ValueError("CompiledBatch.graph: the timeline has other states than the chain")
        g = gtsam.NonlinearFactorGraph(self.chain)
        for k, ms in enumerate(tl.measurements):
            for m in ms:
                if m.kind in (GNSS, MAP_FIX):
                    g.add(self.fixes.factor(k, m, robust))
        return g

    def solve(self, tl: Timeline, covariance_of: np.ndarray | None = None) -> GraphResult:
        """Levenberg-Marquardt over the whole drive (the mount fixed).  With a Cauchy kernel anywhere, a first
        solve with Huber (convex) brings the estimate into the basin where Cauchy rejects outliers safely."""
        return _with_deep_stack(self._solve, tl, covariance_of)

    def _solve(self, tl: Timeline, covariance_of: np.ndarray | None) -> GraphResult:
        cfg = self.cfg
        M = len(self.times)
        iters = 0
        values = self.values
        if has_cauchy(tl) and cfg.lm.huber_warm_start and not self.solved:
            warm_graph = self.graph(convex_kernels(tl))
            values, iters = _warm_start(warm_graph, values, cfg, self.ordering)
            if self.warm_estimate:
                self.values, self.solved = values, True
                # the variance components read the covariance of the states that hold a GNSS fix or a map fix
                wanted = np.arange(M) if covariance_of is None else np.unique(covariance_of)
                wanted = [k for k in wanted.tolist() if any(m.kind in (GNSS, MAP_FIX) for m in tl.measurements[k])]
                return GraphResult(_states(values, M), self._marginals(warm_graph, values, np.array(wanted, int)),
                                   None, None, iters, float("nan"))
        graph = self.graph(tl)
        result, it2, err = _lm(graph, values, cfg, ordering=self.ordering)
        del values
        self.values, self.solved, self.converged = result, True, True
        return GraphResult(_states(result, M), self._marginals(graph, result, covariance_of), None, None,
                           iters + it2, err)

    def _marginals(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                   covariance_of: np.ndarray | None) -> np.ndarray | None:
        """The pose covariances of the states ``covariance_of`` (default all; NaN elsewhere)."""
        if not self.cfg.covariance:
            return None
        M = len(self.times)
        which = np.arange(M) if covariance_of is None else np.asarray(covariance_of)
        marg = gtsam.Marginals(graph, values)
        cov = np.full((M, 6, 6), np.nan)
        for k in np.unique(which).tolist():
            cov[k] = marg.marginalCovariance(X(k))
        del marg  # its Bayes tree: as large as the graph's linearisation
        return cov


def solve_batch_compiled(tl: Timeline, cfg: FusionConfig, init: list[State] | None = None,
                         covariance_of: np.ndarray | None = None) -> GraphResult:
    """One batch solve of ``tl`` from ``init`` (default: ``initial_states``)."""
    return CompiledBatch(tl, cfg, init).solve(tl, covariance_of)


def solve_isam2_compiled(tl: Timeline, cfg: FusionConfig, causal_init) -> GraphResult:
    """iSAM2 on the compiled factors of ``CompiledBatch`` (``isam2.solver = "compiled"``): the same start,
    lag and report as ``graph.solve_isam2`` (both run ``graph.run_isam2``'s loop); GNSS as white noise (no bias
    states), the mount fixed."""
    return _with_deep_stack(_isam2_compiled, tl, cfg, causal_init)


def _isam2_compiled(tl: Timeline, cfg: FusionConfig, causal_init) -> GraphResult:
    t = [float(x) for x in tl.times]
    motion, pseudo = MotionFactors(cfg.motion), PseudoFactors()

    def step(k: int, ms: list, guess: State, prior: StatePrior | None):
        factors = prior_factors(k, prior) if prior is not None else [motion.factor(k, t[k - 1], t[k])]
        graph = gtsam.NonlinearFactorGraph()
        for f in factors + pseudo.factors(k, ms, guess) + fix_factors(k, ms):
            graph.add(f)
        values = gtsam.Values()
        values.insert(X(k), guess.pose)
        values.insert(V(k), _twist(guess))
        return graph, values, [X(k), V(k)]

    def estimate(isam, j: int) -> State:
        twist = isam.calculateEstimateVector(V(j))
        return State(isam.calculateEstimatePose3(X(j)).matrix(), twist[3:].copy(), twist[:3].copy())

    states, cov, _, _ = run_isam2(tl, cfg, causal_init, step, estimate)
    return GraphResult(states, cov if cfg.covariance else None, None)
