"""The README's Python examples run as written, and its commands match .ci/run."""

from __future__ import annotations

import contextlib
import io
import re

from conftest import ROOT

README = (ROOT / "README.md").read_text()


def test_readme_python_examples_run():
    blocks = re.findall(r"```python\n(.*?)```", README, flags=re.S)
    assert blocks, "README has no python example"
    for block in blocks:
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            exec(compile(block, "README.md", "exec"), {})
        assert out.getvalue().strip(), "the example prints nothing"
        if "nsi_jax.terms(" in block:
            assert "(7, 7) (6, 7)" in out.getvalue()


def test_ci_runs_readme_test_command():
    ci = (ROOT / ".ci" / "run").read_text()
    cmd = "python3 -m venv .venv && . .venv/bin/activate && pip install -e '.[test]' && pytest -q"
    assert cmd in README
    assert cmd in ci.splitlines()
