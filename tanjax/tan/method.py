"""The `[tan]` section: which terrain-aiding method runs in the terrain-aiding windows."""

from dataclasses import dataclass, field

METHODS = ("tercom", "pmf", "sitan")


@dataclass(frozen=True)
class TanConfig:
    """The `[tan]` section. `aiding.tercom` holds the terrain-aiding windows of whichever
    method runs (its name is the paper's method, kept so that old configs keep working)."""

    method: str = field(
        default="tercom",
        metadata={"choices": METHODS, "doc": "terrain aiding: TERCOM profile fixes, the point-mass filter or SITAN"},
    )
