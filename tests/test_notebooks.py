"""The notebooks in ``notebooks/`` are stored executed, and what they show is current.

``python notebooks/execute.py`` runs each notebook at its full size and stores its outputs, with
a record per code cell (``metadata["nsi_jax"]``): the hash of the source the outputs came from,
and what the outputs show without their numbers (printed lines with numbers as ``#``; each
figure's titles, axis labels, legend entries, category labels; each image's name).

Here each notebook is executed in a fresh Jupyter kernel (nbclient) at the small size
(``NSI_JAX_NOTEBOOK_SMALL=1``: short horizons, few episodes and steps), with the compilation
caches in the test cache folder (``NSI_JAX_CACHE_DIR``), and what it shows is compared with the
stored record: an edited title, label, legend, printed header or row label, a changed number of
columns or of figures fails, numbers (which differ between the sizes and between runs) do not,
nor what a command logs or a file it wrote holds where the notebook shows it as command output
(03; 04's commands print the same lines at both sizes and are compared).
A cell that raises fails the test; every cell that shows a figure must hold an image output.

At the small size 02 and 03 use the short scenario and sizes of ``tests/test_tuning.py`` and
``tests/test_check.py`` (0.1 s, batch 4, 4 held out), so the episode and gradient programs they
have in common are compiled once per suite (the suite's XLA executables and serialized programs
live where the kernels look: ``CACHE_ROOT``). Mean and CVaR tuning in 02 share one program.
03 and 04 run their ``nsi-jax`` commands in the kernel (``tuning.cli.main``): no interpreter
and jax start per command, and what one command compiled stays loaded for the next.
"""

from __future__ import annotations

import difflib
import importlib.util
import json
import os
import re
import resource
import shutil
import time
from datetime import datetime

import nbformat
import pytest
from conftest import CACHE_ROOT, ROOT

NOTEBOOKS_DIR = ROOT / "notebooks"
_spec = importlib.util.spec_from_file_location("nb_execute", NOTEBOOKS_DIR / "execute.py")
execute = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(execute)

CELL_TIMEOUT_S = 900  # one cell compiling a gradient program cold on a loaded 2-core machine
# a cell that shows a figure: a top-level plt.show() or display(...) (not one inside a function)
SHOWS_FIGURE = re.compile(r"^(?:plt\.show\(\)|display\()", re.MULTILINE)
MAX_NOTEBOOK_KB = 400  # stored with outputs: a few figures at execute.DPI, palette PNGs


def _rerun(name: str) -> str:
    return f"re-run `{execute.COMMAND} {name}` and commit the notebook"


def _code_cells(nb):
    return [(i, c) for i, c in enumerate(nb.cells) if c.cell_type == "code"]


def _head(cell) -> str:
    return (cell.source.splitlines() or [""])[0][:60]


def _images(cell) -> int:
    return sum("image/png" in out.get("data", {}) for out in cell.get("outputs", []))


def _stale_sources(nb) -> list[str]:
    """Code cells whose source is not the one their stored outputs came from."""
    stale = []
    for i, c in _code_cells(nb):
        record = c.metadata.get(execute.KEY, {})
        if record.get("source_sha256") != execute.source_sha256(c.source):
            stale.append(f"cell {i} ({_head(c)!r})")
    return stale


def _shows_diff(stored, fresh) -> list[str]:
    """Cell by cell, what the stored outputs show and a fresh run does not (a unified diff)."""
    out = []
    for (i, s), (_, f) in zip(_code_cells(stored), _code_cells(fresh), strict=True):
        a, b = s.metadata[execute.KEY]["shows"], f.metadata[execute.KEY]["shows"]
        if a != b:
            lines = difflib.unified_diff(
                json.dumps(a, indent=1, sort_keys=True).splitlines(),
                json.dumps(b, indent=1, sort_keys=True).splitlines(),
                "stored",
                "this run",
                lineterm="",
                n=1,
            )
            out.append(f"cell {i} ({_head(s)!r}):\n" + "\n".join(lines))
    return out


def _children_cpu_s() -> float:
    """CPU seconds of this process's finished children (a notebook's kernel, once shut down,
    and the commands it ran): a cost that the load of a shared machine changes less than the
    wall time."""
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _slowest_cells(nb, k: int = 3) -> str:
    def seconds(c) -> float:
        t = c.metadata.get("execution", {})
        a, b = t.get("iopub.execute_input"), t.get("shell.execute_reply")
        if not (a and b):
            return 0.0
        return (datetime.fromisoformat(b) - datetime.fromisoformat(a)).total_seconds()

    cells = sorted(_code_cells(nb), key=lambda ic: -seconds(ic[1]))[:k]
    return ", ".join(f"[{i}] {seconds(c):.0f} s" for i, c in cells)


def test_all_notebooks_present_executed_and_current():
    """The notebooks exist, are stored executed at their full size by the execute script,
    every code cell's outputs come from its present source, and each file stays small."""
    found = sorted(p.name for p in NOTEBOOKS_DIR.glob("*.ipynb"))
    assert found == sorted(execute.NOTEBOOKS)
    for name in execute.NOTEBOOKS:
        path = NOTEBOOKS_DIR / name
        nb = nbformat.read(path, as_version=4)
        nbformat.validate(nb)
        assert _code_cells(nb), name
        meta = nb.metadata.get(execute.KEY)
        assert meta == {"executed_by": execute.COMMAND, "small": False}, (
            f"{name}: not stored executed at full size ({meta}); {_rerun(name)}"
        )
        unrun = [f"cell {i}" for i, c in _code_cells(nb) if c.execution_count is None]
        assert not unrun, f"{name}: {unrun} hold no outputs; {_rerun(name)}"
        stale = _stale_sources(nb)
        assert not stale, f"{name}: outputs older than the source of {stale}; {_rerun(name)}"
        kb = path.stat().st_size / 1024
        assert kb < MAX_NOTEBOOK_KB, f"{name}: {kb:.0f} kB stored (figures too large?)"


def test_stale_source_is_caught():
    """Editing a cell (a figure's title) without executing again is reported, with the fix."""
    nb = nbformat.read(NOTEBOOKS_DIR / execute.NOTEBOOKS[0], as_version=4)
    assert not _stale_sources(nb)
    (i, cell), *_ = ((i, c) for i, c in _code_cells(nb) if "set_title(" in c.source)
    cell.source = cell.source.replace("set_title(", "set_title('edited ' + ", 1)
    assert _stale_sources(nb) == [f"cell {i} ({_head(cell)!r})"]


@pytest.mark.parametrize("name", execute.NOTEBOOKS)
def test_notebook_runs_and_shows_what_is_stored(name, capsys):
    path = NOTEBOOKS_DIR / name
    stored = nbformat.read(path, as_version=4)
    stale = _stale_sources(stored)
    assert not stale, f"{name}: outputs older than the source of {stale}; {_rerun(name)}"
    # the files a notebook writes: as deep in the repository as execute.py's (relative paths
    # that a command writes into them, robot.yaml's model path, read the same), one per process
    out_dir = execute.OUT_DEFAULT.parent / f"notebook-test-{os.getpid()}"
    t0, cpu0 = time.perf_counter(), _children_cpu_s()
    try:  # raises CellExecutionError on any failing cell
        fresh = execute.execute(
            path,
            small=True,
            out_dir=str(out_dir),
            cache_dir=str(CACHE_ROOT),
            timeout_s=CELL_TIMEOUT_S,
        )
    finally:
        shutil.rmtree(NOTEBOOKS_DIR / out_dir, ignore_errors=True)
    wall, cpu = time.perf_counter() - t0, _children_cpu_s() - cpu0
    code = [c for _, c in _code_cells(fresh)]
    errors = [o for c in code for o in c.outputs if o.get("output_type") == "error"]
    assert not errors, errors
    figure_cells = [c for c in code if SHOWS_FIGURE.search(c.source)]
    assert figure_cells, f"{name}: no cell shows a figure"
    missing = [_head(c) for c in figure_cells if _images(c) == 0]
    assert not missing, f"{name}: cells without an image output: {missing}"
    diff = _shows_diff(stored, fresh)
    assert not diff, (
        f"{name}: the stored outputs show something else than the notebook shows now; "
        f"{_rerun(name)}\n" + "\n".join(diff)
    )
    with capsys.disabled():
        print(
            f"\n{name}: {wall:.0f} s, CPU {cpu:.0f} s, {sum(map(_images, code))} images; "
            f"slowest cells {_slowest_cells(fresh)}"
        )


def test_shows_keeps_labels_and_headers_not_numbers():
    """What a cell shows: numbers (signed, decimal, exponent, nan, percentages; a run of them is
    one) become '#', so the size and the run do not matter; words glued to digits (link4,
    franka_ros2) and a table's header and row labels stay; a log whose length depends on the
    size counts once; the output folder reads $OUT; stderr (warnings) is left out, and of a
    command's log only that it is shown; figures' texts read the same way."""

    def figure(title):
        return {"figure": {"suptitle": title, "axes": [{"legend": ["K_null 10"]}]}}

    def cell(*outputs):
        return nbformat.v4.new_code_cell("x", outputs=list(outputs))

    def stdout(text):
        return nbformat.v4.new_output("stream", name="stdout", text=text)

    def shows(steps, value, out_dir):
        log = "".join(f"step {k}/{steps} loss {value * k:.3g}\n" for k in range(steps))
        return execute.cell_shows(
            cell(
                stdout(f"link4 peak {value:.2f} mm -> {-value:.1e}, nan\n{log}"),
                nbformat.v4.new_output("stream", name="stderr", text=f"warning {value}\n"),
                stdout(f"wrote {out_dir}/tuned/gains.yaml  franka_ros2\n"),
                nbformat.v4.new_output(
                    "display_data", data={execute.SHOWS_MIME: figure(f"best {value} in 0.1 s")}
                ),
            ),
            out_dir,
        )

    log = {"text/plain": "compiled in 3 s, margins ok"}
    command = nbformat.v4.new_output(
        "display_data", data=log, metadata={execute.KEY: execute.COMMAND_OUTPUT}
    )
    assert execute.cell_shows(cell(command), "") == [{"command output": True}]
    small, full = shows(2, 0.5, "/tmp/a"), shows(30, 123.25, "../runs/notebooks")
    assert (
        small
        == full
        == [
            {
                "stdout": [
                    "link4 peak # mm -> #, #",
                    "step #/# loss #",
                    "wrote $OUT/tuned/gains.yaml franka_ros2",
                ]
            },
            {"figure": {"suptitle": "best # in # s", "axes": [{"legend": ["K_null #"]}]}},
        ]
    )
    # a table: a column more in the header, or a renamed row label, is a change; a cell that
    # is blank for some values (report.table's change from 0) is not
    lines = execute.text_lines
    assert lines("name before after", "") != lines("name before after change", "")
    assert lines("elbow 1.5", "") != lines("hand 1.5", "")
    assert lines("diverged  0  0", "") == lines("diverged  1  2  +100 %", "")
    assert lines("settling  s  n/a  n/a", "") == lines("settling  s  0.2  0.1  -50 %", "")
    assert lines("nsi_jax 0.1.0", "") == lines(lines("nsi_jax 0.1.0", "")[0], "") == ["nsi_jax #.0"]
    assert lines("g [ 0.  -1.77  0.  ]", "") == lines("g [-0.5  1.  2.25]", "") == ["g [#]"]
