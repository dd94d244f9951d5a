"""Consistency of the engine with the point-mass filter: mean (e / sigma)^2 of the filter's
north and east position over all tracks (none dropped) and output epochs, TERCOM beside.

    python experiments/pmf_consistency.py [--tracks 200] [--set section.key=value ...]

Runs the small end-to-end scenario of the tests (96 s, 12 km fractal map, odometer, baro,
terrain aiding throughout) with tan.method = "pmf" and "tercom"; prints one line each.
"""

import argparse
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

import tanjax
from tanjax.config import apply_overrides, from_dict

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from conftest import SMALL_CONFIG  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tracks", type=int, default=200)
    ap.add_argument("--set", action="append", default=[], dest="overrides")
    a = ap.parse_args()
    for method in ("pmf", "tercom"):
        cfg = from_dict(apply_overrides(tomllib.loads(SMALL_CONFIG), [f"tan.method={method}", *a.overrides]))
        t0 = time.perf_counter()
        res = tanjax.run(cfg, n_tracks=a.tracks)
        o = res.output
        z2 = (o.pos_err[:, :, :2] / o.pos_sigma[:, :, :2]) ** 2
        print(
            f"{method:6s} {a.tracks} tracks ({time.perf_counter() - t0:.0f} s): "
            f"mean (e/sigma)^2 N {z2[..., 0].mean():.2f}"
            f" E {z2[..., 1].mean():.2f}; converged {res.summary.n_converged}/{a.tracks}; mean |e| N/E"
            f" {res.summary.mean_abs_error_ned_m[0]:.1f} / {res.summary.mean_abs_error_ned_m[1]:.1f} m;"
            f" fixes used {np.mean(o.fix_accepted):.2f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
