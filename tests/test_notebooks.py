"""Execute every notebook of ``notebooks/`` top to bottom, as CI does.

Each notebook runs in a fresh ``python3`` kernel whose working directory is ``notebooks/``, with a
timeout per cell; a failing cell fails the test with that cell's source and error. The executed
notebook is written to a temporary folder only: the committed notebooks (and their outputs) are
never rewritten by the test.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

from nbclient.exceptions import (  # noqa: E402  (after the importorskip above)
    CellExecutionError,
    CellTimeoutError,
    DeadKernelError,
)

NOTEBOOK_DIR = Path(__file__).resolve().parents[1] / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))
EXPECTED = ["01_ring_waves.ipynb", "02_train_ppo_ring.ipynb", "03_hierarchy_cher.ipynb",
            "04_differentiable_traffic.ipynb"]
CELL_TIMEOUT_S = 240  # per cell; each notebook runs in well under a minute or two on 2 cores
ANSI = re.compile(r"\x1b\[[0-9;]*m")  # the colours of IPython tracebacks


def test_the_notebooks_are_there():
    missing = sorted(set(EXPECTED) - {p.name for p in NOTEBOOKS})
    assert not missing, f"missing notebooks: {missing}"


def test_notebooks_are_valid_and_carry_no_errors():
    """The committed notebooks are valid nbformat v4 and hold no error outputs."""
    for path in NOTEBOOKS:
        nb = nbformat.read(path, as_version=4)
        nbformat.validate(nb)
        errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
                  if o.get("output_type") == "error"]
        assert not errors, f"{path.name} was committed with an error output"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_executes(path: Path, tmp_path: Path):
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(
        nb, timeout=CELL_TIMEOUT_S, kernel_name="python3",
        resources={"metadata": {"path": str(path.parent)}})  # the kernel's cwd
    try:
        client.execute()
    except CellExecutionError as err:  # str(err) holds the cell's source and its traceback
        pytest.fail(f"{path.name}: a cell failed\n{ANSI.sub('', str(err))}", pytrace=False)
    except CellTimeoutError as err:
        pytest.fail(f"{path.name}: a cell ran over {CELL_TIMEOUT_S} s\n{err}", pytrace=False)
    except DeadKernelError as err:
        pytest.fail(f"{path.name}: the kernel died\n{err}", pytrace=False)
    finally:
        nbformat.write(nb, tmp_path / path.name)  # the executed copy, for inspection
