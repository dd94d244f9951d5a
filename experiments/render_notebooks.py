"""Execute the notebooks on results this script creates and save them with their outputs.

    python experiments/render_notebooks.py [--tracks 20] [--sweep-tracks 4] [--out results/render] [--reuse]

Fast settings: the six Table 2 rows at `--tracks` tracks each (experiments/table2.py), the
IMU x roughness sweep at `--sweep-tracks` per point (experiments/sweep_imu_roughness.py),
and notebooks/your_terrain.ipynb as written (200 tracks on the GeoTIFF it makes). Each
notebook is run in notebooks/ with nbclient and written back in place, its figures as PNG
at 72 dpi. Rerunning the script reruns the Table 2 rows (the sweep resumes) unless
`--reuse` keeps the Table 2 files an earlier run left in OUT.
"""

import argparse
import os
import sys
import time
from pathlib import Path

import nbclient
import nbformat

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))

import sweep_imu_roughness  # noqa: E402
import table2  # noqa: E402


def execute(name, env):
    """Run notebooks/NAME top to bottom with the environment variables `env`; save it in place."""
    path = ROOT / "notebooks" / name
    nb = nbformat.read(path, as_version=4)
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        t0 = time.perf_counter()
        nbclient.NotebookClient(
            nb,
            timeout=1200,
            kernel_name="python3",
            record_timing=False,
            resources={"metadata": {"path": str(path.parent)}},
        ).execute()
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k)
            else:
                os.environ[k] = v
    nbformat.write(nb, path)
    print(f"rendered {path.relative_to(ROOT)} in {time.perf_counter() - t0:.0f} s ({path.stat().st_size / 1e3:.0f} kB)")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tracks", type=int, default=20, help="tracks per Table 2 row (default 20)")
    ap.add_argument("--sweep-tracks", type=int, default=4, help="tracks per sweep point (default 4)")
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "render", help="results directory")
    ap.add_argument("--reuse", action="store_true", help="keep the Table 2 results already in OUT")
    args = ap.parse_args(argv)
    out = args.out.resolve()
    if not (args.reuse and all((out / "table2" / f"{name}.h5").is_file() for name in table2.PAPER)):
        table2.main(["--tracks", str(args.tracks), "--out", str(out / "table2")])
    sweep_imu_roughness.main(["--tracks", str(args.sweep_tracks), "--out", str(out / "sweep")])
    execute("table2.ipynb", {"TANJAX_RESULTS": str(out / "table2")})
    execute("sweeps.ipynb", {"TANJAX_SWEEP_DIR": str(out / "sweep")})
    work = os.path.relpath(out / "your_terrain", ROOT / "notebooks")  # the notebook prints relative paths
    execute("your_terrain.ipynb", {"TANJAX_WORK": work, "TANJAX_TRACKS": "200"})
    return 0


if __name__ == "__main__":
    sys.exit(main())
