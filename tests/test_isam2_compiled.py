"""iSAM2 on GTSAM's compiled factors (``isam2.solver = "compiled"``) against the compiled batch it shares them with."""

import numpy as np
import pytest

from fusionloc.errors import ConfigError
from fusionloc.fusion import FusionConfig, run_estimator
from fusionloc.fusion.simulate import errors, simulate_drive


@pytest.fixture(scope="module")
def drive():
    return simulate_drive(frames=60, seed=0, lod=2, gnss_time_offset=0.1)


def _run(d, name, cfg):
    return run_estimator(name, d.frame_times, d.gnss, d.map_fixes, d.T_body_cam, d.lever_arm, cfg)


def test_compiled_isam2_final_is_the_compiled_batch(drive):
    """With every state kept to the end, iSAM2 minimises the batch's graph: the same positions to 1 cm
    (they differ only in the first state's prior: the causal start's against the batch's weak anchor)."""
    cfg = FusionConfig(isam2={"solver": "compiled", "report": "final"},
                       lm={"solver": "compiled", "variance_components": 0})
    i, b = _run(drive, "isam2", cfg), _run(drive, "batch", cfg)
    dp = np.linalg.norm(i.poses[:, :3, 3] - b.poses[:, :3, 3], axis=1)
    assert dp.max() < 0.01, f"largest position difference {dp.max():.4f} m"


def test_compiled_isam2_lagged_is_as_accurate_as_the_custom_one_without_bias(drive):
    """The fixed-lag estimate on compiled factors against the custom factors' with white GNSS (the same
    model): horizontal median error within 10 % and an NEES of the same size."""
    white = {"bias": {"estimators": ["batch"]}}
    c = errors(_run(drive, "isam2", FusionConfig(isam2={"solver": "compiled"}, gnss=white)), drive.reference)
    u = errors(_run(drive, "isam2", FusionConfig(gnss=white)), drive.reference)
    hc, hu = np.median(c["h"]), np.median(u["h"])
    assert hc < 1.1 * hu, f"h median compiled {hc:.3f} m, custom {hu:.3f} m"
    assert 0.5 < np.mean(c["nees6"]) / np.mean(u["nees6"]) < 2.0


def test_compiled_isam2_refuses_mount_self_calibration(drive):
    cfg = FusionConfig(isam2={"solver": "compiled"}, self_calibrate_mount=True)
    with pytest.raises(ConfigError, match="isam2.solver"):
        _run(drive, "isam2", cfg)
