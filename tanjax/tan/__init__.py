"""Terrain-aided navigation for land vehicles: TERCOM profile correlation, the point-mass
filter and SITAN."""

from tanjax.tan import sitan
from tanjax.tan.method import METHODS, TanConfig
from tanjax.tan.pmf import (
    PmfConfig,
    PmfFix,
    PmfMoments,
    PmfParams,
    PmfState,
    pmf_fix,
    pmf_init,
    pmf_moments,
    pmf_predict,
    pmf_regrid,
    pmf_update,
)
from tanjax.tan.sitan import SitanConfig, SitanParams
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
    profile_age,
    profile_init,
    profile_push,
    profile_shift,
    tercom_fix,
)

__all__ = [
    "METHODS",
    "METRICS",
    "PmfConfig",
    "PmfFix",
    "PmfMoments",
    "PmfParams",
    "PmfState",
    "Profile",
    "SitanConfig",
    "SitanParams",
    "TanConfig",
    "TercomChecks",
    "TercomConfig",
    "TercomFix",
    "TercomParams",
    "correlation_surface",
    "fix_nis",
    "monitor",
    "pmf_fix",
    "pmf_init",
    "pmf_moments",
    "pmf_predict",
    "pmf_regrid",
    "pmf_update",
    "profile_age",
    "profile_init",
    "profile_push",
    "profile_shift",
    "sitan",
    "tercom_fix",
]
