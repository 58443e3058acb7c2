"""The notebooks run top to bottom in a fresh kernel, headless, from elsewhere.

Each notebook in ``notebooks/`` is executed with nbclient from a temporary
working directory (so a model loaded by a path relative to the notebook would
fail), with ``PTSF_NOTEBOOK_TEST=1`` (the notebooks shorten their long runs)
and with Drake's deprecation warnings turned into errors. The notebooks assert
their own physics (barriers held, the nominal alone colliding, ...), so a
notebook whose results drift fails here. Committed notebooks carry no outputs.
"""

import os
from pathlib import Path

import nbformat
import pytest

NOTEBOOKS = sorted(
    (Path(__file__).resolve().parent.parent / "notebooks").glob("*.ipynb")
)
PRELUDE = """\
import warnings
from pydrake.common.deprecation import DrakeDeprecationWarning
warnings.simplefilter("error", DrakeDeprecationWarning)
import matplotlib
matplotlib.use("Agg")"""


def test_the_seven_notebooks_are_there():
    assert [p.stem for p in NOTEBOOKS] == [
        "01_quickstart",
        "02_reproduce_paper",
        "03_reuse_the_filter",
        "04_real_robot_conditions",
        "05_interactive",
        "06_velocity_filter",
        "07_point_cloud",
    ]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_committed_notebook_has_no_outputs(path):
    notebook = nbformat.read(path, as_version=4)
    for cell in notebook.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, path.name


@pytest.mark.slow  # a notebook executed headless (10-40 s)
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_executes(path, tmp_path, monkeypatch):
    from nbclient import NotebookClient

    notebook = nbformat.read(path, as_version=4)
    notebook.cells.insert(0, nbformat.v4.new_code_cell(PRELUDE))
    monkeypatch.setenv("PTSF_NOTEBOOK_TEST", "1")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.chdir(tmp_path)
    client = NotebookClient(
        notebook,
        timeout=300,
        kernel_name="python3",
        resources={"metadata": {"path": str(tmp_path)}},
    )
    client.execute(cwd=str(tmp_path), env=dict(os.environ))
    if path.stem == "01_quickstart":
        # It ran in the temporary directory: its replay landed there.
        assert (tmp_path / "replay.html").stat().st_size > 100_000
