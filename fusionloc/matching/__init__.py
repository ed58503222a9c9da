"""Matchers: real image + virtual render at the prior pose -> 2D-3D correspondences (or a pose).

``get_matcher(name, cfg)`` returns a matcher; ``MATCHERS`` (name -> factory) lists them.  The built-in
matcher modules are imported on first use so that ``import fusionloc.matching`` stays light.
"""

from fusionloc.matching.registry import (
    Matcher,
    MatcherBase,
    MatcherFix,
    MatchResult,
    get_matcher,
    load_builtin_matchers,
    matcher_names,
    register_matcher,
)

#: the paper's seven methods, in its table order
PAPER_METHODS = ("corresponding", "feature_images", "sobel", "canny", "mask", "mask_sobel", "mask_canny")


def __getattr__(name):  # PEP 562: MATCHERS is filled on first access
    if name == "MATCHERS":
        return load_builtin_matchers()
    if name == "MatchingConfig":
        from fusionloc.matching.config import MatchingConfig

        return MatchingConfig
    raise AttributeError(f"module 'fusionloc.matching' has no attribute {name!r}")


__all__ = ["MATCHERS", "PAPER_METHODS", "MatchResult", "Matcher", "MatcherBase", "MatcherFix", "MatchingConfig",
           "get_matcher", "load_builtin_matchers", "matcher_names", "register_matcher"]
