"""The matcher registry: every matcher registers itself by name; the frontend picks one by name.

A matcher is a class (or any callable) taking a :class:`~fusionloc.matching.config.MatchingConfig` and returning
an object with ``match(image, mask, render, vc) -> MatchResult``.  Matchers that only find 2D-3D
correspondences leave ``T_world_cam`` None and the frontend resects them; a matcher that estimates the pose
itself (``model_edges``) fills ``T_world_cam`` and ``cov``.
"""

from __future__ import annotations

import importlib
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from fusionloc.errors import ConfigError
from fusionloc.types import Correspondences

if TYPE_CHECKING:  # pragma: no cover
    from fusionloc.matching.config import MatchingConfig
    from fusionloc.render.camera import Render, VirtualCamera

log = logging.getLogger("fusionloc.matching")

#: modules whose import registers the built-in matchers (a module not written yet is skipped)
BUILTIN_MODULES = ("fusionloc.matching.paper", "fusionloc.matching.model_edges")

#: name -> factory(cfg) of every registered matcher (iterate it for the names)
MATCHERS: dict[str, Callable[..., Matcher]] = {}
_loaded = False


@dataclass(frozen=True)
class MatchResult:
    """What a matcher returns for one frame.

    correspondences: real-image pixels (observations) <-> world points lifted through the virtual render
    T_world_cam: (4,4) pose when the matcher estimates it itself, else None (the frontend resects)
    cov: (6,6) covariance of T_world_cam in [rotation, translation] tangent order (see types.py), or None
    info: JSON-serialisable extras for the per-frame record (counts, timings, diagnostics)
    """

    correspondences: Correspondences
    T_world_cam: np.ndarray | None = None
    cov: np.ndarray | None = None
    info: dict = field(default_factory=dict)


@runtime_checkable
class Matcher(Protocol):
    name: str

    def match(self, image: np.ndarray, mask: np.ndarray | None, render: Render,
              vc: VirtualCamera, sky: np.ndarray | None = None) -> MatchResult:
        """image: (H,W,3) uint8 RGB real image; mask: (H,W) bool building mask of the real image or None;
        render: the virtual render at the prior pose (same camera as the image; a matcher whose class sets
        ``defers_render = True`` gets a DeferredRender, cast when first read); vc: the virtual camera (for
        matchers that re-render); sky: (H,W) bool sky mask (from a Cityscapes mask) or None."""
        ...


def register_matcher(name: str):
    """Class decorator: ``@register_matcher("sobel")`` makes the class available as ``get_matcher("sobel")``."""

    def deco(factory):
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
    return MATCHERS[name](cfg if cfg is not None else MatchingConfig())
