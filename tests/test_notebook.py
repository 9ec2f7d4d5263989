"""Executes notebooks/tune_noise.ipynb at the small size (JAXTMA_NB_SIZE=small) with nbclient.

The kernel is a temporary kernelspec pointing at this interpreter (``sys.executable``), so the
test works in a fresh virtual environment that has ipykernel installed, whatever kernels the
user has registered.
"""

import json
import os
import sys
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK = ROOT / "notebooks" / "tune_noise.ipynb"
KERNEL = "jaxtma-test-python"


@pytest.mark.slow  # the search compiles a dozen programs: minutes even at the small size
def test_tune_notebook_runs_small(tmp_path, monkeypatch):
    spec_dir = tmp_path / "kernels" / KERNEL
    spec_dir.mkdir(parents=True)
    env = {
        "JAXTMA_NB_SIZE": "small",
        # inline, whatever MPLBACKEND the caller has (Agg would drop the figures)
        "MPLBACKEND": "module://matplotlib_inline.backend_inline",
        "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
    }
    (spec_dir / "kernel.json").write_text(
        json.dumps(
            {
                "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
                "display_name": "jaxtma test",
                "language": "python",
                "env": env,
            }
        )
    )
    # JUPYTER_PATH is searched before the user's and the system's data directories.
    monkeypatch.setenv("JUPYTER_PATH", str(tmp_path))
    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(
        nb, kernel_name=KERNEL, timeout=600, resources={"metadata": {"path": str(tmp_path)}}
    )
    client.execute()
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"]
    text = "".join(o.get("text", "") for o in outputs if o.get("output_type") == "stream")
    assert "size: small" in text and "search winner" in text and "clairvoyant" in text
    images = [o for o in outputs if "image/png" in o.get("data", {})]
    assert len(images) >= 4  # landscapes with refinement paths, histograms, error plots
    assert not _warnings(outputs)


def _warnings(outputs):
    """Every stderr text of the outputs that reads as a warning (Python's, scipy's, JAX's)."""
    texts = [
        o.get("text", "")
        for o in outputs
        if o.get("output_type") == "stream" and o.get("name") == "stderr"
    ]
    return [t for t in texts if "warn" in t.lower()]


def test_the_committed_notebook_is_executed_and_printed_no_warning():
    # The notebook in the repository is the executed one (medium size): every code cell ran,
    # and none wrote a warning (the Sobol design draws a power-of-two block since 0.3).
    nb = nbformat.read(NOTEBOOK, as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code and all(c.get("execution_count") for c in code)
    outputs = [o for c in code for o in c.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"]
    assert not _warnings(outputs)
