"""The plug-in measurement interface shared by the factor graph and the iterated EKF.

One object per measurement serves both estimators, so that their comparison is fair:

- ``factors(keys, calib_key=None)`` gives GTSAM factors on the state variables of its time;
- ``linearize(state)`` gives ``Linearization(r, H, R)`` for the filter: the residual r = h(x) (-) z in the
  measurement's own tangent space, its Jacobian H with respect to the 12-dim error state and the noise R;
- ``kind`` names which estimator settings apply (gates, variance components, GNSS bias states),
  ``robust`` is its M-estimator (None: none), ``uses_mount`` says whether ``factors`` takes the shared
  camera mount variable, and ``with_noise`` is the one way to rescale its noise or swap its kernel.

A new sensor is one new file with a subclass of ``Measurement``; the estimators never ask for its type.

The common state at one time is ``State(T_world_body, v_body, w_body)`` (position, attitude, body velocity
and body angular rate: a constant body twist predicts a turning car, a random-walk attitude does not);
its error state is ``[dtheta (3), dp (3), dv (3), dw (3)]`` with right perturbation
``T = T_hat * Exp([dtheta, dp])``, ``v = v_hat + dv``, ``w = w_hat + dw``, i.e. exactly GTSAM's tangent of
(Pose3, Vector3, Vector3), so the Jacobians of both estimators are the same numbers.
"""

from __future__ import annotations

import copy
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import ClassVar, Final, NamedTuple, Self

import gtsam
import numpy as np

from fusionloc.measurements.config import RobustConfig

STATE_DIM = 12

#: the kinds the estimators have settings for (an other kind is gated and weighted as it states)
GNSS: Final = "gnss"
MAP_FIX: Final = "map_fix"


@dataclass(frozen=True)
class State:
    """T_world_body (4,4), body-frame velocity v (3,) m/s and angular rate w (3,) rad/s
    (body x forward, y left, z up)."""

    T: np.ndarray
    v: np.ndarray
    w: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @cached_property
    def pose(self) -> gtsam.Pose3:  # built once: the filter asks a state for it many times an update
        return gtsam.Pose3(self.T)

    def retract(self, delta: np.ndarray) -> State:
        delta = np.asarray(delta, float)
        pose = self.pose.retract(delta[:6])
        out = State(pose.matrix(), self.v + delta[6:9], self.w + delta[9:12])
        out.__dict__["pose"] = pose  # the cached property, without building it again from the matrix
        return out

    def local(self, other: State) -> np.ndarray:
        """The error state d with other = self.retract(d)."""
        return np.concatenate((self.pose.localCoordinates(other.pose), other.v - self.v, other.w - self.w))


class StateKeys(NamedTuple):
    """GTSAM keys of one time's state variables."""

    pose: int
    vel: int
    rate: int


class Linearization(NamedTuple):
    """r = h(x) (-) z (m,), H = dr/d(error state) (m, 12), R (m, m)."""

    r: np.ndarray
    H: np.ndarray
    R: np.ndarray


def with_kernel(base: gtsam.noiseModel.Base, robust: RobustConfig | None) -> gtsam.noiseModel.Base:
    """``base`` wrapped in the configured M-estimator (as it is without one)."""
    if robust is None or robust.kernel == "none":
        return base
    mest = gtsam.noiseModel.mEstimator
    est = (mest.Huber if robust.kernel == "huber" else mest.Cauchy).Create(robust.parameter)
    return gtsam.noiseModel.Robust.Create(est, base)


def noise_model(cov: np.ndarray, robust: RobustConfig | None = None) -> gtsam.noiseModel.Base:
    """A Gaussian with full covariance, wrapped in the configured M-estimator."""
    return with_kernel(gtsam.noiseModel.Gaussian.Covariance(np.asarray(cov, float)), robust)


def robust_weight(e_norm: float, robust: RobustConfig | None) -> float:
    """The IRLS weight rho'(e)/e of GTSAM's M-estimator at a whitened residual norm (1 inside the kernel)."""
    if robust is None or robust.kernel == "none":
        return 1.0
    k = robust.parameter
    if robust.kernel == "huber":
        return 1.0 if e_norm <= k else k / e_norm
    return 1.0 / (1.0 + (e_norm / k) ** 2)


class Measurement(ABC):
    """A measurement at one time ``t`` on that time's state (unary in time)."""

    t: float
    #: residual dimension
    dim: ClassVar[int]
    #: which estimator settings apply: GNSS, MAP_FIX, or the model's own name
    kind: ClassVar[str]
    #: whether the filter may reject it by the innovation gate (pseudo-measurements: no)
    gate: ClassVar[bool] = True
    #: whether r is affine in the error state with a constant H (one Gauss-Newton step is then exact)
    linear: ClassVar[bool] = False
    #: whether ``factors`` uses the shared camera mount variable when it is given
    uses_mount: ClassVar[bool] = False
    #: noise covariance (dim, dim)
    R: np.ndarray
    #: the M-estimator of its factor (and of the filter's robust update); None: plain least squares
    robust: RobustConfig | None = None

    @abstractmethod
    def factors(self, keys: StateKeys, calib_key: int | None = None, robust: bool = True
                ) -> list[gtsam.NonlinearFactor]:
        """GTSAM factors on ``keys`` (and the shared mount variable ``calib_key`` where it applies); with
        ``robust`` False without the M-estimator."""

    @abstractmethod
    def linearize(self, state: State) -> Linearization:
        """Residual, Jacobian with respect to the 12-dim error state, and noise at ``state``."""

    @classmethod
    def linearize_many(cls, ms: Sequence[Measurement], states: Sequence[State]
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``linearize`` of measurements of this class (one residual dimension) each at its state, stacked:
        r (n,m), H (n,m,12), R (n,m,m)."""
        lin = [m.linearize(s) for m, s in zip(ms, states)]
        return np.array([x.r for x in lin]), np.array([x.H for x in lin]), np.array([x.R for x in lin])

    def with_noise(self, scale: float = 1.0, robust: RobustConfig | None = None) -> Self:
        """A copy with the noise covariance multiplied by ``scale`` and, when given, the M-estimator
        ``robust`` instead of its own."""
        out = copy.copy(self)
        out.R = self.R * float(scale)
        if robust is not None:
            out.robust = robust
        return out

    def noise(self, robust: bool = True) -> gtsam.noiseModel.Base:
        """GTSAM's noise model of R, with the M-estimator unless ``robust`` is False."""
        return noise_model(self.R, self.robust if robust else None)

    def nis(self, state: State, P: np.ndarray) -> float:
        """Normalised innovation squared of this measurement against a state with covariance P (12x12)."""
        r, H, R = self.linearize(state)
        S = H @ P @ H.T + R
        return float(r @ np.linalg.solve(S, r))


ErrorFn = Callable[[gtsam.Values], tuple[np.ndarray, Sequence[np.ndarray]]]


def custom_factor(noise: gtsam.noiseModel.Base, keys: list[int], error_fn: ErrorFn) -> gtsam.CustomFactor:
    """A CustomFactor from ``error_fn(values) -> (e, [H per key])``; Jacobians filled only when asked."""

    def _err(this: gtsam.CustomFactor, values: gtsam.Values, jacobians: list[np.ndarray] | None) -> np.ndarray:
        e, Hs = error_fn(values)
        if jacobians is not None:
            for i, H in enumerate(Hs):
                jacobians[i] = H
        return e

    return gtsam.CustomFactor(noise, keys, _err)
