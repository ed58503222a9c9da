"""The matcher registry: every matcher registers itself by name; the frontend picks one by name.

A matcher is a class (or any callable) taking a :class:`~fusionloc.matching.config.MatchingConfig` and returning
a :class:`Matcher`.  Matchers that only find 2D-3D correspondences return a MatchResult without a fix and the
frontend resects them; a matcher that estimates the pose itself (``model_edges``) returns a MatcherFix.
"""

from __future__ import annotations

import importlib
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from fusionloc.errors import ConfigError
from fusionloc.types import CameraModel, Correspondences

if TYPE_CHECKING:  # pragma: no cover
    from fusionloc.matching.config import MatchingConfig
    from fusionloc.render.camera import Render, VirtualCamera

log = logging.getLogger("fusionloc.matching")

#: modules whose import registers the built-in matchers (a module not written yet is skipped)
BUILTIN_MODULES = ("fusionloc.matching.paper", "fusionloc.matching.model_edges.matcher")

#: name -> factory(cfg) of every registered matcher (iterate it for the names)
MATCHERS: dict[str, Callable[..., Matcher]] = {}
_loaded = False


@dataclass(frozen=True)
class MatcherFix:
    """A pose that a matcher estimated itself (model_edges), with what the map fix needs of it.

    T_world_cam: (4,4); cov: (6,6) in [rotation, translation] tangent order (see types.py); n_inliers: the
    observations the pose rests on; residual_rms_px: their robust RMS; sigma0: the a-posteriori std of unit
    weight; iterations: optimiser iterations.
    """

    T_world_cam: np.ndarray
    cov: np.ndarray
    n_inliers: int
    residual_rms_px: float = float("nan")
    sigma0: float = float("nan")
    iterations: int = 0


@dataclass(frozen=True)
class MatchResult:
    """What a matcher returns for one frame.

    correspondences: real-image pixels (observations) <-> world points lifted through the virtual render
    fix: the pose when the matcher estimates it itself, else None (the frontend resects the correspondences)
    reason: why the matcher failed on this frame; empty when it did not (then fix is None)
    info: JSON-serialisable extras for the per-frame record (counts, timings, diagnostics); nothing the
    frontend decides by
    """

    correspondences: Correspondences
    fix: MatcherFix | None = None
    reason: str = ""
    info: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.fix is not None and self.reason:
            raise ValueError(f"a MatchResult with a fix cannot have failed ({self.reason})")

    @property
    def ok(self) -> bool:
        return not self.reason

    @property
    def T_world_cam(self) -> np.ndarray | None:
        return None if self.fix is None else self.fix.T_world_cam

    @property
    def cov(self) -> np.ndarray | None:
        return None if self.fix is None else self.fix.cov


@runtime_checkable
class Matcher(Protocol):
    """What the frontend needs of a matcher (derive from MatcherBase for the defaults).

    name: the registered name; defers_render: True to get the render at the prior as a DeferredRender (cast
    when first read: a matcher that renders its own views may never need it); render_camera: the camera the
    frontend renders the virtual image with for an image of ``camera`` (e.g. a coarser one).  Optional:
    ``prepare(image, camera)``, what the matcher takes from the image alone, made ahead of the frame (in the
    frame loop's prefetch thread); where it is not None, ``match`` gets it as ``prepared=``."""

    name: str
    defers_render: bool

    def render_camera(self, camera: CameraModel) -> CameraModel:
        ...

    def match(self, image: np.ndarray, mask: np.ndarray | None, render: Render,
              vc: VirtualCamera, sky: np.ndarray | None = None) -> MatchResult:
        """image: (H,W,3) uint8 RGB real image; mask: (H,W) bool building mask of the real image or None;
        render: the virtual render at the prior pose at ``render_camera(camera)`` (a DeferredRender where
        ``defers_render``); vc: the virtual camera (for matchers that re-render); sky: (H,W) bool sky mask
        (from a Cityscapes mask) or None."""
        ...


class MatcherBase:
    """The protocol's defaults: the virtual image at the real image's camera, cast before matching."""

    name: str = ""
    defers_render: bool = False

    def render_camera(self, camera: CameraModel) -> CameraModel:
        return camera

    def prepare(self, image: np.ndarray, camera: CameraModel) -> object | None:
        """What the matcher takes from ``image`` alone (at ``camera``), made ahead of its frame; the frontend
        hands a result other than None to ``match`` as ``prepared``.  None: nothing to make ahead."""
        return None


#: what register_matcher checks a matcher class for
_PROTOCOL_MEMBERS = ("match", "render_camera", "defers_render")


def register_matcher(name: str):
    """Class decorator: ``@register_matcher("sobel")`` makes the class available as ``get_matcher("sobel")``."""

    def deco(factory):
        missing = [m for m in _PROTOCOL_MEMBERS if isinstance(factory, type) and not hasattr(factory, m)]
        if missing:
            raise TypeError(f"matcher {name!r} lacks {', '.join(missing)} (derive it from MatcherBase)")
        if name in MATCHERS and MATCHERS[name] is not factory:
            log.debug("matcher %r re-registered", name)
        MATCHERS[name] = factory
        try:
            factory.name = name
        except (AttributeError, TypeError):
            pass
        return factory

    return deco


def load_builtin_matchers() -> dict[str, Callable[..., Matcher]]:
    """Import the built-in matcher modules once (each registers itself); returns MATCHERS."""
    global _loaded
    if not _loaded:
        _loaded = True
        for mod in BUILTIN_MODULES:
            try:
                importlib.import_module(mod)
            except ModuleNotFoundError as e:
                if e.name != mod:
                    raise
                log.debug("matcher module %s not present", mod)
    return MATCHERS


def matcher_names() -> list[str]:
    return list(load_builtin_matchers())


def get_matcher(name: str, cfg: MatchingConfig | None = None) -> Matcher:
    """A ready matcher by name; ``cfg`` None means the defaults.  Unknown names raise ConfigError."""
    from fusionloc.matching.config import MatchingConfig

    load_builtin_matchers()
    if name not in MATCHERS:
        raise ConfigError(f"unknown matcher {name!r}; available: {', '.join(MATCHERS) or '(none)'}")
    return MATCHERS[name](cfg if cfg is not None else MatchingConfig.model_validate({}))
