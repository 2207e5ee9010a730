"""Every command block and Python block of the README runs or parses as written.

Convention: the line right before each ```bash, ```sh, ```console and ```python block, and
before each ```text block whose first line starts with "$ ", is a marker comment

    <!-- readme-test: MODE; replace 'OLD' => 'NEW'; ... -->

MODE is one of
  run     every command runs for real: ``nsi-jax ...`` in this process (exit status 0), in a
          scratch folder holding the repository's ``tests/``, a canonical
          ``runs/panda/gains.yaml`` and a franka_ros2 ``my_robot_params.yaml``; a Python block
          is executed (with the suite's program cache, so it reuses what test_cli compiled).
  parse   every ``nsi-jax ...`` command is parsed by the real argument parser (sub-command,
          option names, choices, required arguments) and not run; the other commands must be
          set-up commands (``python3 -m venv``, ``.``, ``pip``, ``pytest``, ``wait``, variable
          assignments). For commands too heavy for the suite (tune, simulate at real sizes).
  output  the ``$ `` command runs for real in the repository root (read-only commands only)
          and its stdout must equal the rest of the block (trailing blanks aside).
Each ``replace`` edits the block before it runs (smaller sizes for the suite); OLD must occur.
A block without a marker fails the test. ```yaml blocks must load as an EpisodeSpec.
"""

from __future__ import annotations

import contextlib
import io
import re
import shlex
from pathlib import Path

import pytest
import yaml
from conftest import CACHE_ROOT, ROOT, suite_xla_cache

README = (ROOT / "README.md").read_text()
TEST_CMD = "python3 -m venv .venv && . .venv/bin/activate && pip install -e '.[test]' && pytest -q"

BLOCK = re.compile(
    r"(?:<!-- readme-test: (?P<marker>.*?) -->\n)?```(?P<lang>[a-z]*)\n(?P<body>.*?)```", re.S
)
CHECKED = ("bash", "sh", "console", "python")
SETUP_PROGRAMS = ("python3", ".", "source", "pip", "pytest", "wait", "export")
SEPARATORS = ("&&", "||", "&", ";", "|")
FRANKA_FILE = """\
cartesian_impedance_example_controller:
  ros__parameters:
    translational_stiffness: 150.0
    rotational_stiffness: 10.0
    nullspace_stiffness: 20.0
"""


def blocks() -> list[tuple[str, str, str]]:
    """(lang, marker or "", body) of every fenced block of the README, in order."""
    return [(m["lang"], m["marker"] or "", m["body"]) for m in BLOCK.finditer(README)]


def checked_blocks() -> list[tuple[str, str, str]]:
    return [b for b in blocks() if b[0] in CHECKED or (b[0] == "text" and b[2].startswith("$ "))]


def parse_marker(marker: str, body: str) -> tuple[str, str]:
    """(mode, body with the marker's replacements applied)."""
    parts = [p.strip() for p in marker.split(";")]
    mode = parts[0]
    assert mode in ("run", "parse", "output"), f"unknown readme-test mode {mode!r}"
    for part in parts[1:]:
        m = re.fullmatch(r"replace '(.*)' => '(.*)'", part)
        assert m, f"bad readme-test option {part!r}"
        assert m[1] in body, f"readme-test replace: {m[1]!r} not in the block"
        body = body.replace(m[1], m[2])
    return mode, body


def commands(body: str) -> list[list[str]]:
    """The block's simple commands as argv lists: continuations joined, comments dropped,
    split at && ; & |, ``NAME=value`` assignments expanded where ``$NAME`` is used."""
    env: dict[str, str] = {}
    out: list[list[str]] = []
    for line in body.replace("\\\n", " ").splitlines():
        lex = shlex.shlex(line, posix=True, punctuation_chars=True)
        lex.whitespace_split = True
        lex.commenters = "#"
        cmd: list[str] = []
        for tok in [*lex, ";"]:
            if tok in SEPARATORS:
                if len(cmd) == 1 and re.fullmatch(r"[A-Z_]+=.*", cmd[0]):
                    name, value = cmd[0].split("=", 1)
                    env[name] = value
                elif cmd:
                    out.append(cmd)
                cmd = []
            elif tok.startswith("$") and tok[1:] in env:
                cmd.extend(shlex.split(env[tok[1:]]))
            else:
                cmd.append(tok)
    return out


def nsi_jax_parser():
    """The installed ``nsi-jax`` command's parser (nsi_jax.cli + tuning's commands)."""
    from nsi_jax import cli
    from tuning import cli as tuning_cli

    return cli.build_parser((tuning_cli.EXTENSION,))


def run_nsi_jax(argv: list[str]) -> tuple[int, str]:
    """(exit status, stdout) of ``nsi-jax argv`` in this process."""
    from tuning import cli as tuning_cli

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        try:
            code = tuning_cli.main(argv)
        except SystemExit as e:  # argparse: --help, bad options
            code = e.code
    return int(code or 0), out.getvalue()


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    """A folder to run the README's commands in: tests/ of the repository, a canonical
    runs/panda/gains.yaml (default gains) and a franka_ros2 parameter file."""
    import nsi_jax
    from nsi_jax.files.gains_io import save_gains

    d = tmp_path_factory.mktemp("readme")
    (d / "tests").symlink_to(ROOT / "tests")
    (d / "runs" / "panda").mkdir(parents=True)
    robot = nsi_jax.load_robot("panda")
    save_gains(d / "runs" / "panda" / "gains.yaml", nsi_jax.Gains.default(robot), robot)
    (d / "my_robot_params.yaml").write_text(FRANKA_FILE)
    return d


def test_every_command_block_is_marked():
    found = checked_blocks()
    assert len(found) >= 8, "README lost its command blocks?"
    unmarked = [body.splitlines()[0] for _, marker, body in found if not marker]
    assert not unmarked, f"README blocks without a readme-test marker: {unmarked}"


def test_command_splitting():
    """The splitter used below: continuations, comments, separators, variables."""
    body = 'D="--a 1 --b"\nx --c \\\n  2 $D &   # note\ny; z && w\n'
    assert commands(body) == [["x", "--c", "2", "--a", "1", "--b"], ["y"], ["z"], ["w"]]


def test_parser_rejects_what_the_readme_must_not_say():
    """The parse mode is not vacuous: unknown options and bad choices fail it."""
    parser = nsi_jax_parser()
    for argv in (["tune", "--out", "x", "--bogus"], ["export", "g.yaml", "--format", "ros1"]):
        with contextlib.redirect_stderr(io.StringIO()), pytest.raises(SystemExit):
            parser.parse_args(argv)
    parser.parse_args(["tune", "--out", "x", "--family", "crisp"])  # and good ones pass


def test_parse_blocks_parse():
    parser = nsi_jax_parser()
    seen = 0
    for _lang, marker, body in checked_blocks():
        mode, body = parse_marker(marker, body)
        if mode != "parse":
            continue
        for argv in commands(body):
            if argv[0] == "nsi-jax":
                with contextlib.redirect_stderr(io.StringIO()) as err:
                    try:
                        parser.parse_args(argv[1:])
                    except SystemExit as e:
                        pytest.fail(f"{shlex.join(argv)}: {err.getvalue().strip()} ({e.code})")
                seen += 1
            else:
                assert argv[0] in SETUP_PROGRAMS, f"not a set-up command: {shlex.join(argv)}"
    assert seen >= 8, "fewer nsi-jax commands than expected were parsed"


def test_run_blocks_run(scratch, monkeypatch):
    monkeypatch.chdir(scratch)
    monkeypatch.setenv("NSI_JAX_CACHE_DIR", str(CACHE_ROOT))
    ran = 0
    for lang, marker, body in checked_blocks():
        mode, body = parse_marker(marker, body)
        if mode != "run" or lang == "python":
            continue
        for argv in commands(body):
            assert argv[0] == "nsi-jax", f"run blocks run nsi-jax commands only: {argv}"
            code, _ = run_nsi_jax(argv[1:])
            assert code == 0, f"{shlex.join(argv)} exited {code}"
            ran += 1
    assert ran >= 4
    # what the export and import lines wrote
    assert "ros__parameters" in Path("crisp_gains.yaml").read_text()
    assert yaml.safe_load(Path("before.yaml").read_text())["meta"]["robot_side"]["family"] == (
        "franka_ros2"
    )


def test_output_blocks_match(monkeypatch):
    monkeypatch.chdir(ROOT)  # the listings name paths relative to the repository (read only)
    found = 0
    for _lang, marker, body in checked_blocks():
        mode, body = parse_marker(marker, body)
        if mode != "output":
            continue
        first, _, expected = body.partition("\n")
        argv = shlex.split(first.removeprefix("$ "))
        assert argv[0] == "nsi-jax"
        code, out = run_nsi_jax(argv[1:])
        assert code == 0
        got = [line.rstrip() for line in out.strip().splitlines()]
        assert got == [line.rstrip() for line in expected.strip().splitlines()], first
        found += 1
    assert found >= 1


def test_yaml_blocks_are_episode_specs():
    from nsi_jax.simulation.episodes import EpisodeSpec

    specs = [body for lang, _, body in blocks() if lang == "yaml"]
    assert specs
    for body in specs:
        EpisodeSpec.from_dict(yaml.safe_load(body))  # unknown keys or bad ranges raise


def test_python_blocks_run(monkeypatch):
    from nsi_jax.runtime import cache

    python = [(m, b) for lang, m, b in checked_blocks() if lang == "python"]
    assert python, "README has no python example"
    # the suite's program cache: the example's simulate is test_cli's program (same spec,
    # gains, episodes and chunk), so in a full run it is loaded, not compiled
    cache.enable(CACHE_ROOT)
    try:
        for marker, body in python:
            mode, body = parse_marker(marker, body)
            assert mode == "run"
            out = io.StringIO()
            with contextlib.redirect_stdout(out):
                exec(compile(body, "README.md", "exec"), {})
            assert out.getvalue().strip(), "the example prints nothing"
            if "nsi_jax.terms(" in body:
                assert "(7, 7) (6, 7)" in out.getvalue()
    finally:
        suite_xla_cache()


def test_ci_runs_readme_test_command():
    ci = (ROOT / ".ci" / "run").read_text()
    assert TEST_CMD in README
    assert TEST_CMD in ci.splitlines()
