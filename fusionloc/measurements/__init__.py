"""Plug-in measurements: each gives GTSAM factors for the graph and a linearisation for the filter."""

from fusionloc.measurements.base import (
    GNSS,
    MAP_FIX,
    STATE_DIM,
    Linearization,
    Measurement,
    State,
    StateKeys,
    noise_model,
)
from fusionloc.measurements.gnss import GaussMarkovBias, GnssMeasurement, gnss_sigma
from fusionloc.measurements.mapfix import MapFixMeasurement, mapfix_covariance
from fusionloc.measurements.motion import ConstantVelocity, NonHolonomic, StatePrior, Upright, motion_covariance

__all__ = ["GNSS", "MAP_FIX", "STATE_DIM", "Linearization", "Measurement", "State", "StateKeys", "noise_model",
           "GnssMeasurement", "GaussMarkovBias", "gnss_sigma", "MapFixMeasurement", "mapfix_covariance",
           "ConstantVelocity", "StatePrior", "NonHolonomic", "Upright", "motion_covariance"]
