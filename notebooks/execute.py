"""Execute the notebooks in place, with their outputs, at the size a reader wants.

    python notebooks/execute.py                      # all five, full size
    python notebooks/execute.py 02_tune_gains.ipynb  # one of them

Each notebook runs top to bottom in a fresh Jupyter kernel (cwd: this folder; files the
notebooks write go to ``runs/notebooks/``; compiled programs to ``$NSI_JAX_CACHE_DIR``, default
``~/.cache/nsi_jax``). Figures are stored as PNGs at ``DPI`` dots per inch. The notebook file is
replaced only once every cell has run (written to a temporary file beside it, then renamed):
a failing cell leaves the stored notebook as it was.

Every code cell gets a record in its metadata (``metadata["nsi_jax"]``):

* ``source_sha256``: the hash of the source its outputs came from;
* ``shows``: what its outputs show, without the numbers: the printed lines with every number
  replaced by ``#``; each figure's titles, axis labels, legend entries and category labels;
  each image's file name; of a command's log or a file it wrote (a ``display_data`` output
  whose metadata marks it as ``COMMAND_OUTPUT``: timings, cache use, lines and verdicts that
  depend on the numbers) only that it is shown.

``tests/test_notebooks.py`` executes the notebooks at the small size (``NSI_JAX_NOTEBOOK_SMALL=1``)
and compares their ``shows`` with the stored ones, so that an edit of a title, a label or a
printed table's columns without running this script again fails the suite, while numbers
(which differ between the sizes and between runs) do not.
"""

from __future__ import annotations

import argparse
import base64
import hashlib
import io
import os
import re
import sys
import tempfile
import time
from pathlib import Path

import nbformat
from nbclient import NotebookClient

HERE = Path(__file__).resolve().parent
NOTEBOOKS = (
    "01_quickstart.ipynb",
    "02_tune_gains.ipynb",
    "03_gains_for_the_robot.ipynb",
    "04_your_own_arm.ipynb",
    "05_identify_then_tune.ipynb",
)
COMMAND = "python notebooks/execute.py"
DPI = 72  # stored figures: about 40-80 kB each at the notebooks' figure sizes
OUT_DEFAULT = Path("..") / "runs" / "notebooks"  # relative to this folder (the kernel's cwd)
CELL_TIMEOUT_S = 1800  # one cell tuning at full size on a loaded 2-core machine
SHOWS_MIME = "application/vnd.nsi-jax.shows+json"  # what a figure shows; moved to metadata
KEY = "nsi_jax"
# a display_data output with metadata {KEY: COMMAND_OUTPUT}: the log of a command the notebook
# ran, or a file it wrote (timings, cache use, lines and verdicts that depend on the numbers),
# recorded as shown, not read
COMMAND_OUTPUT = "command output"

# Run in the kernel before the notebook (not stored): figures at DPI, and every figure or image
# displayed also gives a SHOWS_MIME summary of its texts beside its PNG.
PRELUDE = f"""
def _nsi_jax_shows_formatter():
    from IPython import get_ipython
    from IPython.core.formatters import BaseFormatter
    from IPython.display import Image
    from matplotlib.figure import Figure
    from traitlets import ObjectName, Unicode

    class ShowsFormatter(BaseFormatter):
        format_type = Unicode({SHOWS_MIME!r})
        print_method = ObjectName("_repr_nsi_jax_shows_")
        _return_type = (dict,)

    def axis_categories(axis):
        mapping = getattr(getattr(axis, "units", None), "_mapping", None)
        return [str(k) for k in mapping] if mapping else []

    def figure(fig):
        axes = []
        for ax in fig.axes:
            legend = ax.get_legend()
            axes.append({{
                "title": ax.get_title(),
                "xlabel": ax.get_xlabel(),
                "ylabel": ax.get_ylabel(),
                "legend": [t.get_text() for t in legend.get_texts()] if legend else [],
                "categories": axis_categories(ax.xaxis) + axis_categories(ax.yaxis),
            }})
        return {{"figure": {{"suptitle": fig.get_suptitle(), "axes": axes}}}}

    def image(img):
        import os

        name = getattr(img, "filename", None)
        return {{"image": os.path.basename(name) if name else img.format}}

    ip = get_ipython()
    f = ShowsFormatter(parent=ip.display_formatter)
    ip.display_formatter.formatters[f.format_type] = f
    # methods, not f.for_type: `%matplotlib inline` takes Figure out of every formatter's types
    Figure._repr_nsi_jax_shows_ = figure
    Image._repr_nsi_jax_shows_ = image
    ip.run_line_magic("config", "InlineBackend.figure_formats = ['png']")
    ip.run_line_magic(
        "config", "InlineBackend.print_figure_kwargs = {{'bbox_inches': 'tight', 'dpi': {DPI}}}"
    )


_nsi_jax_shows_formatter()
del _nsi_jax_shows_formatter
"""

# a number: signed, decimal, exponent; nan, inf, and report tables' n/a (a missing value); not
# the digits of a name (link4, franka_ros2) nor what follows an earlier "#" (0.1.0 -> #.0)
_NUMBER = re.compile(
    r"(?<![\w.#])[-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?|\b(?:nan|inf|n/a)\b"
)


_BRACKET_SPACE = re.compile(r"[\[(] | [\])]")
_NUMBER_RUN = re.compile(r"#(?: #)+")
_PERCENT = re.compile(r"# ?%")


def source_sha256(source: str) -> str:
    return hashlib.sha256(source.encode()).hexdigest()


def without_numbers(text: str, out_dir: str) -> str:
    """``text`` with the output folder as ``$OUT`` and the repository as ``$REPO`` (both differ
    between the test and this script, and between checkouts), every number (percentages too),
    or run of numbers separated by spaces, as one ``#``, whitespace single and none inside
    brackets."""
    folders = {str(HERE.parent): "$REPO"}
    if out_dir:
        folders.update({out_dir: "$OUT", str((HERE / out_dir).resolve()): "$OUT"})  # cwd: HERE
    for path in sorted(folders, key=len, reverse=True):
        text = text.replace(path, folders[path])
    text = " ".join(_NUMBER.sub("#", text).split())
    text = _BRACKET_SPACE.sub(lambda m: m.group(0).strip(), text)  # numpy's "[ #  # ]" padding
    # a percentage is a number, and a run of numbers is one cell: a table's columns are its
    # header's names (a cell left blank for some values, the change from 0, is no lost column)
    return _NUMBER_RUN.sub("#", _PERCENT.sub("#", text))


def text_lines(text: str, out_dir: str) -> list[str]:
    """The non-empty lines of ``text`` without numbers; a run of lines that read the same
    without their numbers (a log of steps, whose length depends on the size) counts once."""
    lines: list[str] = []
    for raw in text.splitlines():
        line = without_numbers(raw, out_dir)
        if line and (not lines or lines[-1] != line):
            lines.append(line)
    return lines


def _strings_without_numbers(record, out_dir: str):
    """A figure's record with :func:`without_numbers` applied to every text in it."""
    if isinstance(record, str):
        return without_numbers(record, out_dir)
    if isinstance(record, dict):
        return {k: _strings_without_numbers(v, out_dir) for k, v in record.items()}
    if isinstance(record, list):
        return [_strings_without_numbers(v, out_dir) for v in record]
    return record


def cell_shows(cell, out_dir: str) -> list:
    """What a code cell's outputs show, in order: its printed text (stdout; stderr, warnings
    included, is left out), each figure and image, each value shown, its error if any."""
    shows: list = []
    printed = ""

    def flush() -> None:
        nonlocal printed
        if lines := text_lines(printed, out_dir):
            shows.append({"stdout": lines})
        printed = ""

    for out in cell.get("outputs", []):
        kind = out.get("output_type")
        if kind == "stream":
            printed += out["text"] if out.get("name") == "stdout" else ""
            continue
        flush()
        data = out.get("data", {})
        if out.get("metadata", {}).get(KEY) == COMMAND_OUTPUT:
            shows.append({"command output": True})  # a command's log: that it is shown, only
        elif SHOWS_MIME in data:
            shows.append(_strings_without_numbers(data[SHOWS_MIME], out_dir))
        elif "text/plain" in data:
            shows.append({"text": text_lines(data["text/plain"], out_dir)})
        elif kind == "error":
            shows.append({"error": out.get("ename", "")})
    flush()
    return shows


def kernel_env(small: bool, out_dir: str, cache_dir: str | None = None) -> dict[str, str]:
    env = dict(os.environ)
    env.pop("MPLBACKEND", None)  # the kernel's inline backend turns figures into image outputs
    env.pop("NSI_JAX_NOTEBOOK_SMALL", None)
    if small:
        env["NSI_JAX_NOTEBOOK_SMALL"] = "1"
    if cache_dir is not None:
        env["NSI_JAX_CACHE_DIR"] = cache_dir
    env["NSI_JAX_NOTEBOOK_OUT"] = out_dir
    # the kernelspec runs "python": the one of this environment (where nsi_jax is installed)
    env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", "")])
    return env


def execute(
    path: Path,
    *,
    small: bool,
    out_dir: str,
    cache_dir: str | None = None,
    timeout_s: float = CELL_TIMEOUT_S,
):
    """Execute the notebook at ``path`` in a fresh kernel and return it (the file is not
    touched), each code cell's metadata holding its ``source_sha256`` and ``shows``.
    Raises nbclient's CellExecutionError when a cell fails."""
    nb = nbformat.read(path, as_version=4)
    nb.cells.insert(0, nbformat.v4.new_code_cell(PRELUDE))
    client = NotebookClient(
        nb,
        timeout=timeout_s,
        kernel_name="python3",
        resources={"metadata": {"path": str(path.parent)}},  # cwd: the notebooks' folder
    )
    client.execute(env=kernel_env(small, out_dir, cache_dir))
    prelude = nb.cells.pop(0)
    assert not prelude.outputs, prelude.outputs  # the prelude printed or raised
    for cell in nb.cells:
        if cell.cell_type != "code":
            continue
        record = {"source_sha256": source_sha256(cell.source), "shows": cell_shows(cell, out_dir)}
        cell.metadata[KEY] = record
        for out in cell.outputs:
            out.get("data", {}).pop(SHOWS_MIME, None)
            if "image/png" in out.get("data", {}):
                out["data"]["image/png"] = smaller_png(out["data"]["image/png"])
            out.get("metadata", {}).pop(SHOWS_MIME, None)
    nb.metadata[KEY] = {"executed_by": COMMAND, "small": small}
    return nb


def smaller_png(png_base64: str) -> str:
    """The PNG with a 256-colour palette (a quarter of the bytes for line plots; the same
    picture to the eye)."""
    from PIL import Image

    image = Image.open(io.BytesIO(base64.b64decode(png_base64)))
    buf = io.BytesIO()
    image.quantize(colors=256, method=Image.Quantize.FASTOCTREE).save(buf, "PNG", optimize=True)
    return base64.b64encode(buf.getvalue()).decode() + "\n"


def write_atomic(nb, path: Path) -> int:
    """Write ``nb`` over ``path`` through a temporary file in the same folder; bytes written."""
    nbformat.validate(nb)
    text = nbformat.writes(nb) + "\n"
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        # the notebook's own permissions (mkstemp's file is private to its user)
        umask = os.umask(0)
        os.umask(umask)
        mode = path.stat().st_mode & 0o7777 if path.exists() else 0o666 & ~umask
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return len(text.encode())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("notebooks", nargs="*", default=list(NOTEBOOKS), help="file names")
    parser.add_argument(
        "--small", action="store_true", help="the test size (NSI_JAX_NOTEBOOK_SMALL=1)"
    )
    args = parser.parse_args(argv)
    for name in args.notebooks:
        path = HERE / Path(name).name
        t0 = time.perf_counter()
        nb = execute(path, small=args.small, out_dir=str(OUT_DEFAULT))
        for cell in nb.cells:  # the timestamps would change the file at every run
            cell.metadata.pop("execution", None)
        size = write_atomic(nb, path)
        print(f"{path.name}: {time.perf_counter() - t0:.0f} s, {size / 1024:.0f} kB", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
