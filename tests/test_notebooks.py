"""The notebooks: stored without outputs, and executed top to bottom here so that they cannot rot."""

from __future__ import annotations

from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("meshcat")
pytest.importorskip("matplotlib")

NOTEBOOKS = sorted((Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))


def test_there_are_the_five_notebooks():
    assert [p.name for p in NOTEBOOKS] == ["01_quick_start.ipynb", "02_batch_evaluation.ipynb", "03_trajectory.ipynb",
                                           "04_cluttered_cell.ipynb", "05_whole_body.ipynb", "reachability.ipynb",
                                           "retargeting.ipynb"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_committed_notebooks_carry_no_outputs(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, (
                f"{path.name}: a cell has outputs; run `python notebooks/strip_outputs.py`")


# The heaviest cells run here on smaller sizes (the notebooks keep their real ones): each
# ``(old, new)`` replaces the text ``old`` in the notebook's code before it runs; an ``old`` that is
# no longer there fails the test, so a shrink cannot silently stop applying.
SHRINK = {
    "01_quick_start": [("q_true = robot.sample(10_000, generator=1)", "q_true = robot.sample(2_000, generator=1)")],
    "03_trajectory": [("K, W = 64, 41\n", "K, W = 16, 41\n")],
    "04_cluttered_cell": [("N = 300\n", "N = 100\n")],
    "retargeting": [("synthetic_clip(name, seconds=1.0)", "synthetic_clip(name, seconds=0.5)")],
}


@pytest.fixture(scope="module")
def kernel(tmp_path_factory):
    """One Python kernel for the notebooks (starting one and importing torch, batchik, matplotlib
    and meshcat in it costs seconds each time); each notebook starts with ``%reset -f``, so that a
    name it uses without defining it still fails as in a fresh kernel."""
    from jupyter_core.utils import run_sync

    host = nbclient.NotebookClient(nbformat.v4.new_notebook(), kernel_name="python3",
                                   resources={"metadata": {"path": str(tmp_path_factory.mktemp("notebooks"))}})
    km = host.create_kernel_manager()
    host.start_new_kernel()
    yield km
    run_sync(km.shutdown_kernel)(now=True)


def test_the_shrinks_apply_to_the_notebooks():
    names = {p.stem for p in NOTEBOOKS}
    assert set(SHRINK) <= names
    for path in NOTEBOOKS:
        code = [c.source for c in nbformat.read(path, as_version=4).cells if c.cell_type == "code"]
        for old, new in SHRINK.get(path.stem, []):
            assert sum(old in src for src in code) == 1, f"{path.name}: stale shrink {old!r}"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs_top_to_bottom(path, kernel):
    from jupyter_core.utils import run_sync

    nb = nbformat.read(path, as_version=4)
    for cell in nb.cells:
        for old, new in SHRINK.get(path.stem, []):
            if cell.cell_type == "code" and old in cell.source:
                cell.source = cell.source.replace(old, new)
    nb.cells.insert(0, nbformat.v4.new_code_cell("%reset -f"))
    client = nbclient.NotebookClient(nb, km=kernel, timeout=600)
    try:
        client.execute()  # raises CellExecutionError, naming the cell, on any error
    except BaseException:
        run_sync(kernel.restart_kernel)(now=True)  # the next notebook gets a fresh kernel
        raise
    finally:
        if client.kc is not None:
            client.kc.stop_channels()
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    assert any("image/png" in o.get("data", {}) for o in outputs), "no figure was drawn"
    if "viz" in "".join(c.source for c in nb.cells):
        html = [o["data"]["text/html"] for o in outputs if "text/html" in o.get("data", {})]
        assert any("MeshCat.Viewer" in h for h in html), "the 3D viewer cell rendered no scene"
