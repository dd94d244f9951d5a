"""The notebooks run top to bottom on small runs (nbclient; notebooks/sweeps.ipynb is run by
test_sweep.py on its sweep), and the committed notebooks carry their outputs and figures
(rendered by experiments/render_notebooks.py) at a modest size."""

import base64
import json
from pathlib import Path

import nbclient
import nbformat
import pytest

from tanjax import io

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = ("table2.ipynb", "sweeps.ipynb", "your_terrain.ipynb")


def execute(name):
    """Run notebooks/NAME (the kernel inherits the environment); its code cells' outputs."""
    nb = nbformat.read(ROOT / "notebooks" / name, as_version=4)
    nbclient.NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(ROOT / "notebooks")}}
    ).execute()
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"]
    return outputs


def text(outputs):
    return "".join(o.get("text", "") for o in outputs if o.get("output_type") == "stream")


def pngs(outputs):
    return [o["data"]["image/png"] for o in outputs if "image/png" in o.get("data", {})]


def test_table2_notebook_runs_on_a_small_run(results_file, monkeypatch):
    monkeypatch.setenv("TANJAX_RESULTS", str(results_file))
    outputs = execute("table2.ipynb")
    assert len(pngs(outputs)) == 1 + 1 + 1  # CEP + envelopes, the map view, pitch + profile of the one file


def test_your_terrain_notebook_goes_from_a_geotiff_to_a_report(tmp_path, monkeypatch):
    monkeypatch.setenv("TANJAX_TRACKS", "4")
    monkeypatch.setenv("TANJAX_WORK", str(tmp_path))
    out = text(execute("your_terrain.ipynb"))
    assert "grid        361 rows (north) x 451 columns (east)" in out  # tanjax terrain info on the GeoTIFF
    assert f"wrote {tmp_path / 'route' / 'trajectory.png'}" in out
    assert f"wrote {tmp_path / 'report' / 'my_study_map.png'}" in out
    res = io.read_results(tmp_path / "my_study.h5")
    assert res.summary.n_tracks == 4 and res.config().terrain.path == "my_dem.tif"
    pmf = io.read_results(tmp_path / "my_study_pmf.h5")  # the same study with the point-mass filter
    assert pmf.summary.n_tracks == 4 and pmf.config().tan.method == "pmf"
    assert "my_study_pmf.h5" in out  # the report of both files, side by side


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_committed_notebook_is_rendered_with_small_figures(name):
    nb = json.loads((ROOT / "notebooks" / name).read_text(encoding="utf-8"))
    code = [c for c in nb["cells"] if c["cell_type"] == "code"]
    assert all(c["execution_count"] is not None for c in code)  # every cell ran, in order
    assert [c["execution_count"] for c in code] == list(range(1, len(code) + 1))
    outputs = [o for c in code for o in c["outputs"]]
    assert not [o for o in outputs if o["output_type"] == "error"]
    figures = [base64.b64decode("".join(p)) for p in pngs(outputs)]
    assert figures and all(f[:8] == b"\x89PNG\r\n\x1a\n" for f in figures)
    assert max(len(f) for f in figures) < 250_000  # PNG at 72 dpi: the map views are ~100-200 kB
