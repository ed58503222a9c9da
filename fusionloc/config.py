"""The validated configuration of a run: one pydantic model composed of every stage's own config.

Files are TOML (``configs/*.toml``).  A file sets only what differs from the defaults; ``preset`` names
another file in ``configs/`` (or a path) whose values come first.  A wrong key or value ends in one line
naming the key and what is allowed.
"""

from __future__ import annotations

import math

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from fusionloc.errors import ConfigError
from fusionloc.focal.config import FocalConfig
from fusionloc.fusion.config import FusionConfig
from fusionloc.matching.config import MatchingConfig
from fusionloc.resection.config import ResectionConfig

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"
ESTIMATORS = ("gnss", "ekf", "isam2", "batch")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class SimulateConfig(_Strict):
    """The synthetic drive made when no drive folder is given (the demo's embedded default)."""

    preset: str = "canyon"
    frames: int = Field(60, ge=2, le=100000)
    seed: int = 0
    width: int = Field(616, ge=32)
    height: int = Field(514, ge=32)
    rate_hz: float = Field(2.0, gt=0)


class DriveConfig(_Strict):
    """Where the frames, GNSS and city models come from."""

    path: str = Field("", description="drive folder (fusionloc-drive format); empty: simulate one")
    adapter: Literal["folder", "route3"] = "folder"
    first_frame: int = Field(0, ge=0)
    max_frames: int | None = Field(None, ge=1)


class GnssDegradeConfig(_Strict):
    """Replace the drive's GNSS with copies of the reference degraded by the urban error model (seeded)."""

    enabled: bool = False
    sigma_m: float = Field(5.0, gt=0)
    seed: int = 0


class RunConfig(_Strict):
    lods: list[int] = Field([2, 3], description="the LoDs to localise against, each its own run; one the drive "
                            "has no model for is left out where another of them runs on that file")
    method: str = "model_edges"
    estimators: list[str] = list(ESTIMATORS)
    out: str = "logs"
    platform: Literal["vehicle", "handheld"] = Field(
        "vehicle", description="vehicle: a car's motion model, the heading from the GNSS track; handheld: photos "
        "seconds to minutes apart, no car constraints, the attitude unknown unless given (fusionloc.prior.PLATFORMS)")
    prior: Literal["causal", "gnss", "reference_perturbed", "offline"] = Field(
        "causal", description="the prior's position: GNSS and the map fixes so far (causal), GNSS alone (gnss), "
        "the reference moved by prior_offset_m (reference_perturbed, for evaluation), or the GNSS-only smoother "
        "over the whole drive (offline: frames independent, so `run --workers` localises them in parallel chunks)")
    prior_attitude: Literal["auto", "track", "given", "compass", "reference_perturbed", "unknown"] = Field(
        "auto", description="the prior's attitude: the causal filter's (track: GNSS track and map fixes), "
        "prior_heading_deg / prior_pitch_deg / prior_roll_deg (given), each photo's EXIF GPSImgDirection with "
        "fusion.compass.sigma_deg (compass: the heading starts within twice that; a photo without one is "
        "searched as unknown), the reference turned by "
        "prior_offset_deg (reference_perturbed), or unknown (the frontend tries heading_starts headings); auto: "
        "the reference's with prior = reference_perturbed, else the platform's")
    prior_offset_m: float = Field(5.0, ge=0, description="the position offset of prior = reference_perturbed")
    prior_offset_deg: float = Field(5.0, ge=0, description="the rotation of a reference_perturbed attitude")
    prior_heading_deg: float | None = Field(None, description="given attitude: compass heading of the body x axis "
                                            "(degrees clockwise from grid north)")
    prior_pitch_deg: float = Field(0.0, description="given attitude: body pitch, nose up positive")
    prior_roll_deg: float = Field(0.0, description="given attitude: body roll, right side down positive")
    prior_attitude_sigma_deg: float = Field(5.0, gt=0, description="how far off a given attitude may be")
    prefetch_frames: bool = Field(True, description="read and segment the next frame in a thread while this "
                                  "one is localised (only where open3d may use more than one core)")
    heading_starts: int = Field(8, ge=1, le=72, description="unknown attitude: headings tried, evenly spaced "
                                "(with a compass: those of them within twice its sigma); the frame's fix comes "
                                "from the one the masks fit best")
    align_heading_window_s: float = Field(
        5.0, ge=0, description="while the causal prior's heading sigma is above align_heading_sigma_deg, take "
        "the heading from the GNSS track within this many seconds; 0: off")
    align_heading_sigma_deg: float = Field(15.0, gt=0)
    honest_aligned_cov: bool = Field(
        False, description="after the heading alignment the prior's rotation sigma is the track fit's (yaw) and "
        "the upright sigmas (roll, pitch), not the predictor's for the attitude it replaced; opt-in, as it "
        "moves which canyon fixes pass without a net gain (docs/route3_nomask.md)")
    heading_guard_deg: float = Field(
        0.0, ge=0, description="turn the causal prior to the past GNSS track's heading when they disagree by "
        "more than this and 3 sigma; 0: off, since the past track lags in turns (docs/benchmarks.md)")
    adapt_search: bool = Field(
        True, description="model_edges: size the along-street multi-start (2.5 sigma, none below 1 m) and the "
        "region search's spread (2 sigma) from the causal prior's covariance")
    region_sigma_floor_m: float = Field(
        1.0, gt=0, description="with adapt_search: the least spread of the region search (within 3 spreads of "
        "the prior), since a LoD2 fix's error persists over frames and the prior is further off than its sigma")
    cull_radius_m: float = Field(250.0, gt=0)
    generalize_lod3_to_lod2: bool = Field(
        False, description="LoD2 = the LoD3 model with openings removed (same buildings)")

    @field_validator("lods")
    @classmethod
    def _lods(cls, v):
        if not v or any(x not in (1, 2, 3) for x in v):
            raise ValueError("lods must be a non-empty list of 1, 2, 3")
        return v

    @field_validator("estimators")
    @classmethod
    def _est(cls, v):
        bad = [x for x in v if x not in ESTIMATORS]
        if bad or not v:
            raise ValueError(f"unknown estimator {bad}; allowed: {', '.join(ESTIMATORS)}")
        return v


class RerunConfig(_Strict):
    save: bool = True
    spawn: bool = False
    connect: str = ""
    image_scale: float = Field(0.5, gt=0, le=1, description="images in the recording are downscaled by this")


class ReportConfig(_Strict):
    enabled: bool = True


class FusionlocConfig(_Strict):
    drive: DriveConfig = DriveConfig()
    simulate: SimulateConfig = SimulateConfig()
    gnss_degrade: GnssDegradeConfig = GnssDegradeConfig()
    run: RunConfig = RunConfig()
    matching: MatchingConfig = MatchingConfig()
    resection: ResectionConfig = ResectionConfig()
    focal: FocalConfig = FocalConfig()
    fusion: FusionConfig = FusionConfig()
    rerun: RerunConfig = RerunConfig()
    report: ReportConfig = ReportConfig()


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _read_toml(path: Path, seen: tuple = ()) -> dict:
    if path in seen:
        raise ConfigError(f"{path}: preset cycle")
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: invalid TOML ({e})") from None
    preset = data.pop("preset", None)
    if preset:
        p = Path(preset)
        if not p.suffix:
            p = CONFIG_DIR / f"{preset}.toml"
        elif not p.is_absolute():
            p = (path.parent / p) if (path.parent / p).exists() else CONFIG_DIR / p
        data = _merge(_read_toml(p, seen + (path,)), data)
    return data


def _error_line(e: ValidationError, source: str) -> str:
    err = e.errors()[0]
    key = ".".join(str(x) for x in err["loc"])
    if err["type"] == "extra_forbidden":
        parent = FusionlocConfig
        for part in err["loc"][:-1]:
            ann = parent.model_fields.get(str(part)) if hasattr(parent, "model_fields") else None
            parent = ann.annotation if ann is not None else None
            if parent is None:
                break
        allowed = ", ".join(parent.model_fields) if parent is not None and hasattr(parent, "model_fields") else "?"
        return f"{source}: unknown key '{key}' (allowed here: {allowed})"
    return f"{source}: {key}: {err['msg']} (got {err.get('input')!r})"


def target_config(target: Path) -> tuple[Path | None, dict]:
    """A command's TARGET, a config file or a drive folder, as (config path or None, overrides)."""
    target = Path(target)
    if target.is_dir():
        return None, {"drive": {"path": str(target)}}
    if target.is_file():
        return target, {}
    raise ConfigError(f"{target}: neither a config file nor a drive folder")


def load_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> FusionlocConfig:
    """Defaults <- preset chain <- file <- overrides (a nested dict, e.g. {"run": {"lods": [3]}})."""
    data: dict = {}
    source = "the options" if overrides else "defaults"  # without a file, a wrong value came from the options
    if path is not None:
        path = Path(path)
        data = _read_toml(path)
        source = str(path)
    if overrides:
        data = _merge(data, overrides)
    from fusionloc.prior import PLATFORMS

    data = _merge(PLATFORMS.get((data.get("run") or {}).get("platform", "vehicle"), {}), data)
    try:
        cfg = FusionlocConfig.model_validate(data)
    except ValidationError as e:
        raise ConfigError(_error_line(e, source)) from None
    _check_finite(cfg, source)
    return cfg


def _check_finite(model: BaseModel, source: str, prefix: str = "") -> None:
    """No setting takes inf or nan: a bound, floor or sigma of inf breaks the arithmetic far from the config."""
    for name, value in model:
        key = f"{prefix}{name}"
        if isinstance(value, BaseModel):
            _check_finite(value, source, key + ".")
        values = value if isinstance(value, (list, tuple)) else [value]
        for v in values:
            if isinstance(v, float) and not math.isfinite(v):
                raise ConfigError(f"{source}: {key} = {v}: must be a finite number")


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v)} to TOML")


def to_toml(data: dict, prefix: str = "") -> str:
    """Write nested dicts of scalars and lists as TOML (None values are left out: they mean 'default')."""
    lines, tables = [], []
    for k, v in data.items():
        if v is None:
            continue
        if isinstance(v, dict):
            tables.append((k, v))
        else:
            lines.append(f"{k} = {_toml_value(v)}")
    out = "\n".join(lines) + ("\n" if lines else "")
    for k, v in tables:
        name = f"{prefix}.{k}" if prefix else k
        out += f"\n[{name}]\n" + to_toml(v, name)
    return out


def dump_config(cfg: FusionlocConfig) -> str:
    return to_toml(cfg.model_dump(mode="json"))
