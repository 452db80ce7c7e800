"""The notebooks run: each is executed top to bottom in a fresh kernel (nbclient), so
none can rot. They are committed with their outputs; this also checks that."""

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
EXPECTED = ["01_quickstart", "02_gain_sensitivity", "03_parameter_sensitivity",
            "04_smc_switching", "05_robustness", "06_network"]


def test_the_notebooks_are_there():
    assert [p.stem for p in NOTEBOOKS] == EXPECTED


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::DeprecationWarning")
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_executes_and_is_committed_with_outputs(path):
    import nbformat
    from nbclient import NotebookClient

    nb = nbformat.read(path, as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code and all(c.get("execution_count") for c in code), (
        f"{path.name} is committed without outputs: run "
        f"`jupyter execute --inplace {path.relative_to(ROOT)}`")
    assert not any(o.get("output_type") == "error" for c in code for o in c.get("outputs", []))
    client = NotebookClient(nb, timeout=600, kernel_name="python3",
                            resources={"metadata": {"path": str(path.parent)}})
    client.execute()  # raises CellExecutionError, naming the cell, on any failure
    assert all(c.get("execution_count") for c in nb.cells if c.cell_type == "code")
