"""Terrain-aided navigation: TERCOM profile correlation (for land vehicles)."""

from tanjax.tan.tercom import (
    METRICS,
    Profile,
    TercomChecks,
    TercomConfig,
    TercomFix,
    TercomParams,
    correlation_surface,
    fix_nis,
    monitor,
    profile_init,
    profile_push,
    profile_shift,
    tercom_fix,
)

__all__ = [
    "METRICS",
    "Profile",
    "TercomChecks",
    "TercomConfig",
    "TercomFix",
    "TercomParams",
    "correlation_surface",
    "fix_nis",
    "monitor",
    "profile_init",
    "profile_push",
    "profile_shift",
    "tercom_fix",
]
