"""Material codes of the true world: ``pattern * 100 + variant`` (variant picks a colour of the pattern)."""

from __future__ import annotations

import numpy as np

N_VARIANTS = 8

NONE, PLASTER, BRICK, GLASS, FRAME, ROOF_TILE, ROOF_FLAT, ASPHALT, MARKING, PAVING, CAR_PAINT, CAR_GLASS, \
    TYRE, FOLIAGE, BARK, METAL, WOOD, GRASS, CONCRETE, SIGN = range(20)


def mat(pattern: int, variant: int = 0) -> int:
    return int(pattern) * 100 + int(variant) % 100


def pattern_of(m):
    return np.asarray(m) // 100


def variant_of(m):
    return np.asarray(m) % 100


#: base colours (linear-ish sRGB 0-1) per pattern, one row per variant
PALETTE: dict[int, np.ndarray] = {
    NONE: np.array([[0.5, 0.5, 0.5]]),
    PLASTER: np.array([[0.86, 0.80, 0.68], [0.78, 0.74, 0.70], [0.90, 0.86, 0.78], [0.80, 0.68, 0.55],
                       [0.70, 0.72, 0.74], [0.88, 0.78, 0.60], [0.72, 0.62, 0.56], [0.92, 0.92, 0.90]]),
    BRICK: np.array([[0.55, 0.27, 0.20], [0.62, 0.33, 0.24], [0.48, 0.24, 0.18], [0.66, 0.42, 0.30],
                     [0.52, 0.30, 0.25], [0.58, 0.36, 0.28], [0.45, 0.28, 0.22], [0.70, 0.50, 0.38]]),
    GLASS: np.array([[0.10, 0.13, 0.16]]),
    FRAME: np.array([[0.92, 0.92, 0.90], [0.30, 0.22, 0.15], [0.85, 0.85, 0.85], [0.20, 0.20, 0.22],
                     [0.90, 0.90, 0.88], [0.45, 0.32, 0.20], [0.95, 0.95, 0.95], [0.35, 0.36, 0.38]]),
    ROOF_TILE: np.array([[0.55, 0.22, 0.15], [0.45, 0.20, 0.16], [0.35, 0.33, 0.34], [0.60, 0.30, 0.18],
                         [0.28, 0.26, 0.28], [0.50, 0.25, 0.18], [0.40, 0.18, 0.14], [0.58, 0.35, 0.25]]),
    ROOF_FLAT: np.array([[0.45, 0.45, 0.44], [0.38, 0.37, 0.36], [0.52, 0.50, 0.47], [0.35, 0.35, 0.37]]),
    ASPHALT: np.array([[0.22, 0.22, 0.23]]),
    MARKING: np.array([[0.85, 0.85, 0.82]]),
    PAVING: np.array([[0.58, 0.56, 0.54], [0.50, 0.48, 0.46]]),
    CAR_PAINT: np.array([[0.75, 0.75, 0.77], [0.08, 0.08, 0.09], [0.55, 0.08, 0.08], [0.12, 0.20, 0.45],
                         [0.90, 0.90, 0.90], [0.35, 0.36, 0.38], [0.15, 0.30, 0.20], [0.70, 0.60, 0.40]]),
    CAR_GLASS: np.array([[0.06, 0.07, 0.09]]),
    TYRE: np.array([[0.05, 0.05, 0.05]]),
    FOLIAGE: np.array([[0.20, 0.32, 0.10], [0.25, 0.38, 0.12], [0.17, 0.28, 0.11], [0.30, 0.40, 0.15]]),
    BARK: np.array([[0.28, 0.22, 0.16]]),
    METAL: np.array([[0.30, 0.32, 0.33], [0.15, 0.15, 0.16], [0.60, 0.62, 0.63]]),
    WOOD: np.array([[0.35, 0.22, 0.12], [0.45, 0.30, 0.18]]),
    GRASS: np.array([[0.28, 0.40, 0.16], [0.33, 0.44, 0.20]]),
    CONCRETE: np.array([[0.65, 0.64, 0.61], [0.55, 0.55, 0.53]]),
    SIGN: np.array([[0.10, 0.25, 0.65], [0.80, 0.10, 0.10], [0.95, 0.95, 0.95]]),
}


def base_colour(m: np.ndarray) -> np.ndarray:
    """(N,3) base colour of each material code."""
    m = np.asarray(m)
    out = np.empty(m.shape + (3,))
    pat, var = pattern_of(m), variant_of(m)
    for p in np.unique(pat):
        sel = pat == p
        pal = PALETTE.get(int(p), PALETTE[NONE])
        out[sel] = pal[var[sel] % len(pal)]
    return out
