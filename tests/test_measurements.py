"""Every plug-in's Jacobian (filter linearisation and GTSAM factor) against central differences."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import C, V, W, X

from fusionloc.fusion.config import FusionConfig
from fusionloc.geometry import se3_exp
from fusionloc.measurements import (
    ConstantVelocity,
    GnssMeasurement,
    MapFixMeasurement,
    State,
    StateKeys,
    StatePrior,
    mapfix_covariance,
)
from fusionloc.types import GnssFix, MapFix

EPS = 1e-6


def _random_state(rng) -> State:
    return State(se3_exp(np.r_[rng.normal(0, 0.8, 3), rng.normal(0, 20, 3)]), rng.normal(0, 5, 3),
                 rng.normal(0, 0.3, 3))


def _num_jac(f, x0: State, dim=12) -> np.ndarray:
    cols = []
    for i in range(dim):
        d = np.zeros(12)
        d[i] = EPS
        cols.append((f(x0.retract(d)) - f(x0.retract(-d))) / (2 * EPS))
    return np.column_stack(cols)


def _factor_jacobians(factor, values) -> list[np.ndarray]:
    """Unwhitened Jacobian blocks of a (non-robust, Gaussian) GTSAM factor, in its key order."""
    jf = factor.linearize(values)
    A, _ = jf.jacobian()
    H = np.linalg.solve(factor.noiseModel().R(), A)
    dims = [values.dim() and _dim(values, k) for k in factor.keys()]
    out, c = [], 0
    for d in dims:
        out.append(H[:, c:c + d])
        c += d
    return out


def _dim(values, key) -> int:
    return 6 if gtsam.Symbol(key).chr() in (ord("x"), ord("c")) else 3


def _values(state: State, k: int = 0, values=None) -> gtsam.Values:
    v = values if values is not None else gtsam.Values()
    v.insert(X(k), state.pose)
    v.insert(V(k), state.v)
    v.insert(W(k), state.w)
    return v


def _num_jac_factor(factor, values: gtsam.Values, key, dim) -> np.ndarray:
    cols = []
    for i in range(dim):
        d = np.zeros(dim)
        d[i] = EPS
        vp, vm = gtsam.Values(values), gtsam.Values(values)
        if dim == 6:
            p = values.atPose3(key)
            vp.update(key, p.retract(d))
            vm.update(key, p.retract(-d))
        else:
            p = values.atVector(key)
            vp.update(key, p + d)
            vm.update(key, p - d)
        cols.append((factor.unwhitenedError(vp) - factor.unwhitenedError(vm)) / (2 * EPS))
    return np.column_stack(cols)


def _mapfix(rng, lod=2) -> MapFix:
    A = rng.normal(0, 1, (6, 6))
    cov = A @ A.T * 1e-3 + np.eye(6) * 1e-4
    return MapFix(t=1.0, T_world_cam=se3_exp(np.r_[rng.normal(0, 1, 3), rng.normal(0, 20, 3)]), cov=cov, lod=lod)


def _mount(rng) -> np.ndarray:
    return se3_exp(np.r_[rng.normal(0, 1, 3), rng.normal(0, 1, 3)])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gnss_linearize_and_factor_jacobians(seed):
    rng = np.random.default_rng(seed)
    x = _random_state(rng)
    m = GnssMeasurement(GnssFix(0.0, rng.normal(0, 10, 3), np.array([3.0, 3.0, 6.0])), rng.normal(0, 1, 3))
    r, H, R = m.linearize(x)
    np.testing.assert_allclose(H, _num_jac(lambda s: m.linearize(s).r, x), atol=1e-6)
    np.testing.assert_allclose(R, np.diag([9.0, 9.0, 36.0]))
    values = _values(x)
    (f,) = m.factors(StateKeys(X(0), V(0), W(0)), robust=False)
    np.testing.assert_allclose(f.unwhitenedError(values), r, atol=1e-9)
    (Hf,) = _factor_jacobians(f, values)
    np.testing.assert_allclose(Hf, H[:, :6], atol=1e-6)


def test_linearize_many_is_linearize_of_each():
    """The stacked linearisation (the variance components read every fix at once) equals each fix's own:
    GNSS fixes with different lever arms and sigmas, and map fixes through the per-fix default."""
    rng = np.random.default_rng(7)
    states = [_random_state(rng) for _ in range(5)]
    cases = [[GnssMeasurement(GnssFix(float(i), rng.normal(0, 10, 3), rng.uniform(0.5, 6.0, 3)), rng.normal(0, 1, 3))
              for i in range(5)],
             [MapFixMeasurement(_mapfix(rng), _mount(rng)) for _ in range(5)]]
    for ms in cases:
        r, H, R = type(ms[0]).linearize_many(ms, states)
        for i, (m, x) in enumerate(zip(ms, states)):
            ri, Hi, Rri = m.linearize(x)
            np.testing.assert_allclose(r[i], ri, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(H[i], Hi, rtol=1e-12, atol=1e-12)
            np.testing.assert_array_equal(R[i], Rri)


def test_gnss_sigma_floor_and_override():
    cfg = FusionConfig().gnss
    fix = GnssFix(0.0, np.zeros(3), np.array([0.1, 0.2, 8.0]))
    m = GnssMeasurement(fix, np.zeros(3), cfg)
    np.testing.assert_allclose(np.sqrt(np.diag(m.R)), [1.0, 1.0, 8.0])
    cfg2 = cfg.model_copy(update={"sigma_override_m": (4.0, 4.0, 9.0)})
    np.testing.assert_allclose(np.sqrt(np.diag(GnssMeasurement(fix, np.zeros(3), cfg2).R)), [4, 4, 9])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_mapfix_jacobians_and_prior_equivalence(seed):
    rng = np.random.default_rng(seed)
    x = _random_state(rng)
    fix = _mapfix(rng)
    Tbc = _mount(rng)
    m = MapFixMeasurement(fix, Tbc, FusionConfig().map_fix)
    r, H, R = m.linearize(x)
    np.testing.assert_allclose(H, _num_jac(lambda s: m.linearize(s).r, x), atol=1e-5)
    # the fast graph form (a prior on the body pose) has the same Mahalanobis distance as the camera form
    values = _values(x)
    (f,) = m.factors(StateKeys(X(0), V(0), W(0)), robust=False)
    np.testing.assert_allclose(2 * f.error(values), r @ np.linalg.solve(R, r), rtol=1e-8)
    (Hf,) = _factor_jacobians(f, values)
    np.testing.assert_allclose(Hf, _num_jac_factor(f, values, X(0), 6), atol=1e-5)
    # self-calibration form: a CustomFactor on (pose, mount)
    values.insert(C(0), gtsam.Pose3(Tbc))
    (fc,) = m.factors(StateKeys(X(0), V(0), W(0)), calib_key=C(0), robust=False)
    np.testing.assert_allclose(fc.unwhitenedError(values), r, atol=1e-9)
    HT, HC = _factor_jacobians(fc, values)
    np.testing.assert_allclose(HT, _num_jac_factor(fc, values, X(0), 6), atol=1e-5)
    np.testing.assert_allclose(HC, _num_jac_factor(fc, values, C(0), 6), atol=1e-5)


def test_mapfix_model_error_per_lod():
    rng = np.random.default_rng(0)
    cfg = FusionConfig().map_fix
    fix = _mapfix(rng, lod=3)
    e3, e2 = cfg.error_for(3), cfg.error_for(2)
    assert e3.position_m < e2.position_m  # LoD3 is the finer model
    d = np.diag(mapfix_covariance(fix, cfg)) - np.diag(fix.cov)
    np.testing.assert_allclose(d, np.r_[np.full(3, np.deg2rad(e3.rotation_deg) ** 2), np.full(3, e3.position_m ** 2)])
    fix2 = _mapfix(rng, lod=2)
    d2 = np.diag(mapfix_covariance(fix2, cfg)) - np.diag(fix2.cov)
    np.testing.assert_allclose(d2[3:], e2.position_m ** 2)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_motion_jacobians(seed):
    rng = np.random.default_rng(seed)
    xi, xj = _random_state(rng), _random_state(rng)
    mm = ConstantVelocity(0.5, FusionConfig().motion)
    e, A, B = mm.error(xi.pose, xi.v, xi.w, xj.pose, xj.v, xj.w)
    np.testing.assert_allclose(A, _num_jac(lambda s: mm.error(s.pose, s.v, s.w, xj.pose, xj.v, xj.w)[0], xi),
                               atol=1e-5)
    np.testing.assert_allclose(B, _num_jac(lambda s: mm.error(xi.pose, xi.v, xi.w, s.pose, s.v, s.w)[0], xj),
                               atol=1e-5)
    values = _values(xj, 1, _values(xi, 0))
    (f,) = mm.factors(StateKeys(X(0), V(0), W(0)), StateKeys(X(1), V(1), W(1)))
    np.testing.assert_allclose(f.unwhitenedError(values), e, atol=1e-9)
    blocks = _factor_jacobians(f, values)
    for blk, key, dim in zip(blocks, [X(0), V(0), W(0), X(1), V(1), W(1)], [6, 3, 3, 6, 3, 3]):
        np.testing.assert_allclose(blk, _num_jac_factor(f, values, key, dim), atol=1e-5)


def test_motion_predict_is_exact_for_constant_twist_and_f_matches_numeric():
    rng = np.random.default_rng(3)
    x = _random_state(rng)
    mm = ConstantVelocity(0.7)
    pred, F, Q = mm.predict(x)
    e, _, _ = mm.error(x.pose, x.v, x.w, pred.pose, pred.v, pred.w)
    np.testing.assert_allclose(e, 0, atol=1e-9)
    # F maps a perturbation of x to the perturbation of the prediction
    Fn = _num_jac(lambda s: pred.local(mm.predict(s)[0]), x)
    np.testing.assert_allclose(F, Fn, atol=1e-5)
    assert np.all(np.linalg.eigvalsh(Q) > 0)


def test_state_prior_jacobian():
    rng = np.random.default_rng(4)
    x, x0 = _random_state(rng), _random_state(rng)
    p = StatePrior(0.0, x0, np.eye(12))
    r, H, _ = p.linearize(x)
    np.testing.assert_allclose(H, _num_jac(lambda s: p.linearize(s).r, x), atol=1e-5)
    values = _values(x)
    fs = p.factors(StateKeys(X(0), V(0), W(0)))
    np.testing.assert_allclose(np.concatenate([f.unwhitenedError(values) for f in fs]), r, atol=1e-9)


def test_nonholonomic_jacobian_and_factor():
    from fusionloc.measurements import NonHolonomic

    rng = np.random.default_rng(5)
    x = _random_state(rng)
    m = NonHolonomic(0.0, 0.1)
    r, H, R = m.linearize(x)
    np.testing.assert_allclose(r, x.v[1:])
    np.testing.assert_allclose(H, _num_jac(lambda s: m.linearize(s).r, x), atol=1e-6)
    (f,) = m.factors(StateKeys(X(0), V(0), W(0)))
    values = _values(x)
    np.testing.assert_allclose(2 * f.error(values), r @ np.linalg.solve(R, r), rtol=1e-6)


@pytest.mark.parametrize("seed", [0, 1])
def test_gnss_bias_factor_jacobians(seed):
    """GNSS on a bias variable: z = p + R l + b; its Jacobians (pose, bias) against central differences,
    its noise the white share; the Gauss-Markov factor between two biases likewise."""
    from gtsam.symbol_shorthand import B

    from fusionloc.fusion.config import GnssModelConfig
    from fusionloc.measurements import GaussMarkovBias

    rng = np.random.default_rng(seed)
    x = _random_state(rng)
    cfg = GnssModelConfig(bias={"fraction": 0.75, "tau_s": 20.0}, robust={"kernel": "none"})
    m = GnssMeasurement(GnssFix(0.0, rng.normal(0, 10, 3), np.array([2.0, 2.0, 4.0])), rng.normal(0, 1, 3), cfg)
    b = rng.normal(0, 2, 3)
    values = _values(x)
    values.insert(B(0), b)
    f = m.biased_factor(StateKeys(X(0), V(0), W(0)), B(0))
    np.testing.assert_allclose(f.unwhitenedError(values), m.linearize(x).r + b, atol=1e-9)
    Hp, Hb = _factor_jacobians(f, values)
    np.testing.assert_allclose(Hp, _num_jac_factor(f, values, X(0), 6), atol=1e-6)
    np.testing.assert_allclose(Hb, _num_jac_factor(f, values, B(0), 3), atol=1e-6)
    np.testing.assert_allclose(f.noiseModel().covariance(), 0.25 * m.R, atol=1e-12)
    np.testing.assert_allclose(m.bias_sigma(), np.sqrt(0.75) * np.array([2.0, 2.0, 4.0]))
    gm = GaussMarkovBias(5.0, 20.0, m.bias_sigma())
    assert gm.phi == pytest.approx(np.exp(-0.25))
    np.testing.assert_allclose(gm.q, m.bias_sigma() ** 2 * (1 - np.exp(-0.5)))  # stationary: same sigma
    values.insert(B(1), rng.normal(0, 2, 3))
    g = gm.factor(B(0), B(1))
    np.testing.assert_allclose(g.unwhitenedError(values), values.atVector(B(1)) - gm.phi * b, atol=1e-12)
    for key, H in zip((B(0), B(1)), _factor_jacobians(g, values)):
        np.testing.assert_allclose(H, _num_jac_factor(g, values, key, 3), atol=1e-6)


@pytest.mark.parametrize("seed", [7, 8])
def test_upright_jacobian_and_factor(seed):
    """The level-car pseudo-measurement: its residual is about (roll, pitch) in size and largest upside
    down (no false minimum there), and its Jacobian matches central differences and the factor's own."""
    from scipy.spatial.transform import Rotation

    from fusionloc.measurements import Upright

    rng = np.random.default_rng(seed)
    x = _random_state(rng)
    m = Upright(0.0, np.deg2rad(3.0), np.deg2rad(10.0))
    r, H, R = m.linearize(x)
    np.testing.assert_allclose(H, _num_jac(lambda s: m.linearize(s).r, x), atol=1e-6)
    (f,) = m.factors(StateKeys(X(0), V(0), W(0)))
    values = _values(x)
    np.testing.assert_allclose(f.unwhitenedError(values), r, atol=1e-9)
    np.testing.assert_allclose(2 * f.error(values), r @ np.linalg.solve(R, r), rtol=1e-9)
    (Hf,) = _factor_jacobians(f, values)
    np.testing.assert_allclose(Hf, H[:, :6], atol=1e-6)
    # a car rolled by 2 deg (any yaw): |r| = 2 sin 1 deg; level: 0; upside down: 2
    yaw = rng.uniform(-np.pi, np.pi)
    for roll, want in ((0.0, 0.0), (2.0, 2 * np.sin(np.deg2rad(1.0))), (180.0, 2.0)):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("ZYX", [yaw, 0.0, np.deg2rad(roll)]).as_matrix()
        assert np.linalg.norm(m.linearize(State(T, np.zeros(3))).r) == pytest.approx(want, abs=1e-12)


def test_batched_se3_of_the_sparse_solver_matches_gtsam():
    from fusionloc.fusion.sparse import adjoint, jr_inv, se3_exp, se3_log

    rng = np.random.default_rng(6)
    xi = np.column_stack([rng.normal(0, 0.3, (20, 3)), rng.normal(0, 5, (20, 3))])  # per-step motions
    xi[0, :3] = 1e-9  # the small-angle branch
    T = se3_exp(xi)
    for k in range(len(xi)):
        np.testing.assert_allclose(T[k], gtsam.Pose3.Expmap(xi[k]).matrix(), atol=1e-12)
        np.testing.assert_allclose(jr_inv(xi[k:k + 1])[0], gtsam.Pose3.LogmapDerivative(xi[k]), atol=1e-6)
        np.testing.assert_allclose(adjoint(T[k:k + 1])[0], gtsam.Pose3(T[k]).AdjointMap(), atol=1e-12)
    np.testing.assert_allclose(se3_log(T), xi, atol=1e-9)


class _Altimeter:
    """A sensor the estimators have never heard of, defined here as a user would in one new file: the
    body height z = p_z (a barometer referenced to the map)."""

    @staticmethod
    def make(t: float, height: float, sigma: float):
        from fusionloc.measurements import Linearization, Measurement, noise_model
        from fusionloc.measurements.base import custom_factor

        class Altimeter(Measurement):
            dim = 1
            kind = "altimeter"

            def __init__(self):
                self.t, self.z, self.R = float(t), float(height), np.array([[sigma ** 2]])

            def linearize(self, state):
                H = np.zeros((1, 12))
                H[0, 3:6] = state.T[:3, :3][2]  # dp_world = R dp_body
                return Linearization(np.array([state.T[2, 3] - self.z]), H, self.R)

            def factors(self, keys, calib_key=None, robust=True):
                def fn(values):
                    r, H, _ = self.linearize(State(values.atPose3(keys.pose).matrix(), np.zeros(3)))
                    return r, [H[:, :6]]

                return [custom_factor(noise_model(self.R), [keys.pose], fn)]

        return Altimeter()


def test_a_new_sensor_plugs_into_every_estimator():
    """A measurement kind defined outside the package enters the EKF, the batch and iSAM2 through the
    interface alone, and its information shows: the height error falls well below the GNSS-only one."""
    from fusionloc.fusion import CausalInitializer, build_measurements, run_ekf, solve_batch, solve_isam2, timeline_for
    from fusionloc.fusion.simulate import simulate_drive

    d = simulate_drive(frames=40, seed=4, lod=2, availability=0.0)
    cfg = FusionConfig()
    base = build_measurements(d.gnss, [], d.T_body_cam, d.lever_arm, cfg)
    rng = np.random.default_rng(0)
    alt = [_Altimeter.make(t, T[2, 3] + rng.normal(0, 0.02), 0.02) for t, T in zip(d.frame_times, d.reference.poses)]
    truth = d.reference.poses[:, 2, 3]
    for extra, limit in (([], None), (alt, 0.1)):
        tl = timeline_for(d.frame_times, base + extra, cfg)
        idx = tl.frame_state
        runs = {"ekf": run_ekf(tl, cfg)[0],
                "batch": solve_batch(tl, d.T_body_cam, cfg).states,
                "isam2": solve_isam2(tl, d.T_body_cam, cfg, CausalInitializer(cfg)).states}
        for name, states in runs.items():
            err = np.median(np.abs(np.array([states[i].T[2, 3] for i in idx]) - truth)[10:])
            if limit is None:
                assert err > 0.2, (name, err)  # GNSS alone: its vertical error is metres
            else:
                assert err < limit, (name, err)


def test_gnss_bias_chain_with_a_kernel_lets_the_bias_jump():
    """GnssBiasConfig.robust on the Gauss-Markov step: a small step costs what the Gaussian's does, a jump
    into an NLOS episode (tens of sigmas) costs far less, so one step explains the episode."""
    from gtsam.symbol_shorthand import B

    from fusionloc.measurements import GaussMarkovBias
    from fusionloc.measurements.config import RobustConfig

    cauchy = RobustConfig(kernel="cauchy", parameter=2.385)
    sigma = np.array([1.0, 1.0, 2.0])
    plain, robust = GaussMarkovBias(0.2, 30.0, sigma), GaussMarkovBias(0.2, 30.0, sigma, cauchy)
    for jump, same in ((0.01, True), (30.0, False)):
        values = gtsam.Values()
        values.insert(B(0), np.zeros(3))
        values.insert(B(1), np.array([jump, 0.0, 0.0]))
        e_plain, e_robust = plain.factor(B(0), B(1)).error(values), robust.factor(B(0), B(1)).error(values)
        if same:
            assert e_robust == pytest.approx(e_plain, rel=1e-3)
        else:
            assert e_robust < 0.01 * e_plain
    p0 = GaussMarkovBias.prior(B(0), sigma, cauchy)
    values = gtsam.Values()
    values.insert(B(0), np.array([30.0, 0.0, 0.0]))
    assert p0.error(values) < 0.1 * GaussMarkovBias.prior(B(0), sigma).error(values)


@pytest.mark.parametrize("heading_deg", [0.0, 30.0, 90.0, -135.0])
def test_compass_jacobian_noise_and_factors(heading_deg):
    """A photo's compass: zero residual where the optical axis looks along the heading with the image level; the
    Jacobian against central differences and GTSAM's own; the noise is the heading, roll and elevation sigmas
    whatever tangent basis GTSAM picks for each direction (its order flips at 0 and 90 deg)."""
    from scipy.spatial.transform import Rotation

    from fusionloc.geometry import R_BODY_CAM_FORWARD
    from fusionloc.measurements.compass import CompassHeading
    from fusionloc.measurements.config import CompassModelConfig
    from fusionloc.types import CompassFix

    T_bc = np.eye(4)
    T_bc[:3, :3] = R_BODY_CAM_FORWARD  # the camera looks along the body x axis, image down = body -z
    m = CompassHeading(CompassFix(0.0, heading_deg), T_bc,
                       CompassModelConfig(sigma_deg=10.0, vertical_sigma_deg=40.0, roll_sigma_deg=5.0))

    def looking(turn_deg=0.0, tilt_deg=0.0, roll_deg=0.0) -> State:
        T = np.eye(4)  # body yaw from east, counter-clockwise; nose up is a negative turn about body y
        T[:3, :3] = Rotation.from_euler("ZYX", [90.0 - heading_deg + turn_deg, -tilt_deg, roll_deg],
                                        degrees=True).as_matrix()
        return State(T, np.zeros(3))

    assert np.abs(m.linearize(looking()).r).max() < 1e-12
    assert abs((m.body_yaw - np.deg2rad(90.0 - heading_deg) + np.pi) % (2 * np.pi) - np.pi) < 1e-9
    # whitened: a tenth of each sigma is 0.1; a tilt shows in both directions (optical axis, image down)
    for (turn, tilt, roll), want in (((1.0, 0, 0), 0.1), ((0, 0, 0.5), 0.1), ((0, 4.0, 0), 0.1 * np.sqrt(2))):
        r = m.linearize(looking(turn, tilt, roll)).r
        assert np.sqrt(r @ np.linalg.solve(m.R, r)) == pytest.approx(want, rel=3e-3), (turn, tilt, roll)
    x = _random_state(np.random.default_rng(int(heading_deg) % 7))
    r, H, R = m.linearize(x)
    np.testing.assert_allclose(H, _num_jac(lambda s: m.linearize(s).r, x), atol=1e-6)
    assert np.all(H[:, 3:] == 0)
    values = _values(x)
    fs = m.factors(StateKeys(X(0), V(0), W(0)), robust=False)
    np.testing.assert_allclose(np.concatenate([f.unwhitenedError(values) for f in fs]), r, atol=1e-9)
    np.testing.assert_allclose(np.vstack([_factor_jacobians(f, values)[0] for f in fs]), H[:, :6], atol=1e-6)
    np.testing.assert_allclose(2 * sum(f.error(values) for f in fs), r @ np.linalg.solve(R, r), rtol=1e-9)


@pytest.mark.parametrize("solver", ["gtsam", "compiled"])
def test_the_photos_compass_gives_every_estimator_the_heading(solver):
    """Photos 0.5 s apart with 3 m GNSS: the track never becomes long enough for a heading, so without the
    compass the filter never starts and the smoothers' heading is a guess; with it (8 deg noise) every
    estimator looks within a few degrees of the truth, and the image stays level (roll about the optical axis)."""
    from fusionloc.fusion import run_estimator
    from fusionloc.geometry import R_BODY_CAM_FORWARD
    from fusionloc.types import CompassFix

    rng = np.random.default_rng(3)
    t = np.arange(20) * 0.5
    yaw_true = np.deg2rad(20.0)  # from east, counter-clockwise: compass 70
    walk = np.c_[np.cos(yaw_true), np.sin(yaw_true), 0.0] * 1.2 * t[:, None]
    gnss = [GnssFix(tt, p + np.r_[rng.normal(0, 3.0, 2), rng.normal(0, 1.0)], np.array([3.0, 3.0, 3.0]))
            for tt, p in zip(t, walk)]
    compass = [CompassFix(tt, 70.0 + rng.normal(0, 8.0)) for tt in t]
    T_bc = np.eye(4)
    T_bc[:3, :3] = R_BODY_CAM_FORWARD
    from fusionloc.config import load_config

    cfg = load_config(None, {"run": {"platform": "handheld"}, "fusion": {"lm": {"solver": solver}}}).fusion
    # the causal filter follows each photo's compass (a handheld camera turns freely), the smoothers average them
    for name, limit in (("ekf", 10.0), ("isam2", 5.0), ("batch", 5.0)):
        traj = run_estimator(name, t, gnss, [], T_bc, np.zeros(3), cfg, compass)
        yaw = np.arctan2(traj.poses[:, 1, 0], traj.poses[:, 0, 0])
        err = np.degrees(np.abs((yaw - yaw_true + np.pi) % (2 * np.pi) - np.pi))
        assert np.median(err) < limit, (name, np.round(err, 1))
        roll = np.degrees(np.arctan2(traj.poses[:, 2, 1], traj.poses[:, 2, 2]))
        assert np.abs(roll).max() < 10.0, (name, np.round(roll, 1))
    ekf_alone = run_estimator("ekf", t, gnss, [], T_bc, np.zeros(3), cfg)
    assert np.all(np.isclose(np.sqrt(ekf_alone.cov[:, 2, 2]), np.pi))  # no heading without it
