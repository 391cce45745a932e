"""Every notebook runs top to bottom (nbclient, the venv's python3 kernel) on the tiny test sweeps,
so that they cannot rot; they are committed without outputs. bayesian_langevin needs no run: it
samples its own model and asserts that the samples match the exact posterior."""

from __future__ import annotations

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

from test_analysis_cli import make_tiny_sweeps  # the sweeps are shared with the CLI tests

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"


@pytest.fixture(scope="module")
def tiny_sweeps(tmp_path_factory):
    return make_tiny_sweeps(tmp_path_factory.getbasetemp() / "tiny_sweeps")


def _inputs(name: str, request: pytest.FixtureRequest) -> dict[str, str]:
    if name == "bayesian_langevin":
        return {}
    sweeps = request.getfixturevalue("tiny_sweeps")
    first_run = str(sorted(sweeps["alpha"].glob("0-*"))[0])
    return {"quickstart": {"TDLM_RUN_DIR": first_run},
            "phase_diagram": {"TDLM_SWEEP_DIR": str(sweeps["alpha"])},
            "overlap_structure": {"TDLM_RUN_DIR": first_run}}[name]


def test_every_notebook_is_tested():
    assert sorted(p.stem for p in NOTEBOOKS.glob("*.ipynb")) == ["bayesian_langevin", "overlap_structure",
                                                                 "phase_diagram", "quickstart"]


@pytest.mark.parametrize("name", ["quickstart", "phase_diagram", "overlap_structure", "bayesian_langevin"])
def test_notebook_runs_and_is_committed_without_outputs(name, request, monkeypatch):
    nb = nbformat.read(NOTEBOOKS / f"{name}.ipynb", as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert all(not c.outputs and c.execution_count is None for c in code)
    for key, value in _inputs(name, request).items():
        monkeypatch.setenv(key, value)  # the kernel inherits the environment
    executed = NotebookClient(nb, kernel_name="python3", timeout=120,
                              resources={"metadata": {"path": str(NOTEBOOKS)}}).execute()
    outputs = [o for c in executed.cells if c.cell_type == "code" for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    assert any("image/png" in o.get("data", {}) for o in outputs)  # the figures were drawn
