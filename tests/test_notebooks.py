"""The notebooks run: each is executed top to bottom in a fresh kernel (nbclient), so
none can rot. They are committed with their outputs from their full sizes; here they run
at the small sizes of `SMALL`, injected after their `parameters` cell as papermill does."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
EXPECTED = ["01_quickstart", "02_gain_sensitivity", "03_parameter_sensitivity",
            "04_smc_switching", "05_robustness", "06_network"]

# The sizes each notebook runs at here: every cell still runs, on less work. The full
# sizes, which the committed outputs come from, are in each notebook's `parameters` cell.
SMALL = {
    "01_quickstart": "HORIZON = 3.0\nN_SAVE = 61",
    "02_gain_sensitivity": "N_GRID = 3\nHORIZON = 2.0",
    "03_parameter_sensitivity": ("RLC_HORIZON = 7.0\nN_SAVE_RLC = 141\n"
                                 "GEN_HORIZON = 6.0\nN_SAVE_GEN = 61"),
    # the full 5 s: at the sweep's lowest M0 the exact sign loses the surface after ~4 s
    "04_smc_switching": "N_SAVE = 201\nN_SWEEP = 3",
    # 8 scenarios, one of which fails (its load power goes through zero)
    "05_robustness": "N_SAMPLES = 8\nN_SAVE = 51",
    "06_network": ("HORIZON = 0.15\nN_SAVE = 76\nN_SAVE_FEEDER = 31\nTUNE_HORIZON = 0.05\n"
                   "N_PROFILES = 2\nGRID_K1 = (10.0, 1000.0)\nGRID_K2 = (1.0,)\nTUNE_STEPS = 1"),
}


def assigned(source):
    """The names a cell of plain assignments sets."""
    return {t.id for node in ast.parse(source).body if isinstance(node, ast.Assign)
            for t in node.targets if isinstance(t, ast.Name)}


def parameters_cell(nb):
    cells = [k for k, c in enumerate(nb.cells) if "parameters" in c.metadata.get("tags", [])]
    assert len(cells) == 1, f"{len(cells)} cells tagged `parameters`, expected one"
    return cells[0]


def test_the_notebooks_are_there():
    assert [p.stem for p in NOTEBOOKS] == EXPECTED
    assert sorted(SMALL) == EXPECTED


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_has_one_parameters_cell_that_small_overrides(path):
    import nbformat

    nb = nbformat.read(path, as_version=4)
    k = parameters_cell(nb)
    first_code = next(i for i, c in enumerate(nb.cells) if c.cell_type == "code")
    assert k == first_code, "the parameters cell is the first code cell"
    full = assigned(nb.cells[k].source)
    small = assigned(SMALL[path.stem])
    # a misspelt name would run the notebook at its full size without a word
    assert small and small <= full, f"SMALL sets {sorted(small - full)}, not parameters"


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
    k = parameters_cell(nb)
    nb.cells.insert(k + 1, nbformat.v4.new_code_cell(
        SMALL[path.stem], metadata={"tags": ["injected-parameters"]}))
    client = NotebookClient(nb, timeout=600, kernel_name="python3",
                            resources={"metadata": {"path": str(path.parent)}})
    client.execute()  # raises CellExecutionError, naming the cell, on any failure
    assert all(c.get("execution_count") for c in nb.cells if c.cell_type == "code")
