"""The notebooks in ``notebooks/`` run top to bottom and show their figures.

Each notebook is executed in a fresh Jupyter kernel (nbclient) at the small size
(``NSI_JAX_NOTEBOOK_SMALL=1``: short horizons, few episodes and steps), with the compilation
caches in the test cache folder (``NSI_JAX_CACHE_DIR``). At that size 02 and 03 use the short
scenario and sizes of ``tests/test_tuning.py`` and ``tests/test_check.py`` (0.1 s, batch 4, 4
held out), so the episode and gradient programs they have in common are compiled once per
suite (the suite's XLA executables and serialized programs live where the kernels look:
``CACHE_ROOT``); the cost is compiling the others (franka_ros2's law, the 04 arm, the 01
rollouts). Mean and CVaR tuning in 02 share one gradient program.
A cell that raises fails the test; every cell that shows a figure must hold an image output.
The committed notebooks must carry no outputs.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import nbformat
import pytest
from conftest import CACHE_ROOT, ROOT
from nbclient import NotebookClient

NOTEBOOKS_DIR = ROOT / "notebooks"
EXPECTED = (
    "01_quickstart.ipynb",
    "02_tune_gains.ipynb",
    "03_gains_for_the_robot.ipynb",
    "04_your_own_arm.ipynb",
)

CELL_TIMEOUT_S = 900  # one cell compiling a gradient program cold on a loaded 2-core machine
SHOWS_FIGURE = ("plt.show()", "display(")


def _kernel_env(out_dir: Path) -> dict[str, str]:
    env = dict(os.environ)
    env.pop("MPLBACKEND", None)  # the kernel's inline backend turns figures into image outputs
    env["NSI_JAX_NOTEBOOK_SMALL"] = "1"
    env["NSI_JAX_CACHE_DIR"] = str(CACHE_ROOT)
    env["NSI_JAX_NOTEBOOK_OUT"] = str(out_dir)
    # the kernelspec runs "python": the one of this environment (where nsi_jax is installed)
    env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", "")])
    return env


def _images(cell) -> int:
    return sum("image/png" in out.get("data", {}) for out in cell.get("outputs", []))


def test_all_notebooks_present_and_stripped():
    """The four notebooks exist, and git holds them without outputs or execution counts."""
    found = sorted(p.name for p in NOTEBOOKS_DIR.glob("*.ipynb"))
    assert found == sorted(EXPECTED)
    for name in EXPECTED:
        nb = nbformat.read(NOTEBOOKS_DIR / name, as_version=4)
        nbformat.validate(nb)
        code = [c for c in nb.cells if c.cell_type == "code"]
        assert code, name
        for c in code:
            assert not c.outputs and c.execution_count is None, f"{name}: outputs not stripped"


@pytest.mark.parametrize("name", EXPECTED)
def test_notebook_runs_and_shows_figures(name, tmp_path, capsys):
    nb = nbformat.read(NOTEBOOKS_DIR / name, as_version=4)
    client = NotebookClient(
        nb,
        timeout=CELL_TIMEOUT_S,
        kernel_name="python3",
        resources={"metadata": {"path": str(NOTEBOOKS_DIR)}},  # cwd: the notebooks' folder
    )
    t0 = time.perf_counter()
    client.execute(env=_kernel_env(tmp_path))  # raises CellExecutionError on any failing cell
    wall = time.perf_counter() - t0
    code = [c for c in nb.cells if c.cell_type == "code"]
    errors = [o for c in code for o in c.outputs if o.get("output_type") == "error"]
    assert not errors, errors
    figure_cells = [c for c in code if any(s in c.source for s in SHOWS_FIGURE)]
    assert figure_cells, f"{name}: no cell shows a figure"
    missing = [c.source.splitlines()[0] for c in figure_cells if _images(c) == 0]
    assert not missing, f"{name}: cells without an image output: {missing}"
    with capsys.disabled():
        print(f"\n{name}: {wall:.0f} s, {sum(map(_images, code))} images")
