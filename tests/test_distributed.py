"""Several processes through jax.distributed (issue 13): two processes on 127.0.0.1 (CPU, Gloo,
one device each) give the single-process ``simulate`` metrics and tuning gradient for the same
key; the command line runs on two processes with process 0 alone writing; an unreachable
coordinator fails fast with one line; bad options are refused before JAX starts. Issue 31:
one of two processes killed mid-``simulate`` or mid-``tune`` stops the other within a minute
with one line naming it (exit 2, nothing written), ``tune --resume`` then gives the
uninterrupted gains byte for byte, and a checkpoint that one process cannot see is refused in
one line on every process.

The processes run tests/distributed_worker.py (small: 4 episodes of 0.1 s, test_tuning's
scenario). They use the suite's cache folder (``$NSI_JAX_TEST_CACHE`` or ``.jax_cache``) so a
second run of the suite loads the XLA executables instead of compiling them again. Every
process is started in its own session and killed with its group at the time limit.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import ROOT

from nsi_jax.errors import ConfigError
from nsi_jax.runtime import distributed

WORKER = Path(__file__).resolve().with_name("distributed_worker.py")
CACHE_ROOT = Path(os.environ.get("NSI_JAX_TEST_CACHE", str(ROOT / ".jax_cache")))
# Wall-clock bound of one group of processes. Each process traces the reverse-mode gradient
# program (several processes bypass the serialized-program cache): measured 318 s for the
# three workers together on 2 shared cores with the XLA cache warm, most of it that trace.
TIMEOUT_S = 900
# float32 results of the same per-episode programs vectorized over 2 vs 4 episodes and, for
# the gradient, reduced over the episodes in another order: round-off only (measured: ≤ 2e-6
# on every metric field, 8e-7 on the gradient), compared as ‖a − b‖ / ‖a‖ per field (an
# elementwise ratio on entries near zero, e.g. a 1e-6 gradient component, measures nothing).
REL_TOL = 1e-5


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    env["JAX_PLATFORMS"] = "cpu"
    env.pop("XLA_FLAGS", None)  # one CPU device per process (nsi_jax sets its own flag)
    env["PYTHONUNBUFFERED"] = "1"
    env["NSI_JAX_CACHE_DIR"] = str(CACHE_ROOT)  # the command line's caches: the suite's
    return env


def _start(args: list, log: Path) -> tuple[subprocess.Popen, Path]:
    f = open(log, "w")
    p = subprocess.Popen(
        [sys.executable, *map(str, args)],
        cwd=ROOT,
        env=_env(),
        stdout=f,
        stderr=subprocess.STDOUT,
        start_new_session=True,  # its own process group: killed as a whole at the time limit
    )
    p._log_file = f
    return p, log


def _wait(procs: list, timeout: float = TIMEOUT_S) -> list[int]:
    """Return codes of every process; at the time limit, kill every group and fail."""
    t0 = time.monotonic()
    try:
        while any(p.poll() is None for p, _ in procs):
            if time.monotonic() - t0 > timeout:
                pytest.fail(f"processes still running after {timeout} s:\n" + _tails(procs))
            time.sleep(0.5)
    finally:
        for p, _ in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
            p._log_file.close()
    return [p.returncode for p, _ in procs]


def _tails(procs) -> str:
    lines = []
    for p, log in procs:
        text = [x for x in log.read_text(errors="replace").splitlines() if x.strip()]
        lines.append(f"--- {log.name} (rc {p.poll()})\n" + "\n".join(text[-15:]))
    return "\n".join(lines)


def _python_module(*args: str) -> list[str]:
    return ["-m", "tuning.cli", *args]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Single-process and two-process results of the worker (all three at once)."""
    d = tmp_path_factory.mktemp("distributed")
    coordinator = f"127.0.0.1:{_free_port()}"
    procs = [_start([WORKER, d / "single.npz", CACHE_ROOT], d / "single.log")]
    for i in (0, 1):
        args = [WORKER, d / "multi.npz", CACHE_ROOT, coordinator, 2, i]
        procs.append(_start(args, d / f"multi{i}.log"))
    rcs = _wait(procs)
    assert rcs == [0, 0, 0], _tails(procs)
    with np.load(d / "single.npz") as a, np.load(d / "multi.npz") as b:
        return dict(a), dict(b)


def _rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(a), 1e-30))


@pytest.mark.heavy  # three processes tracing the gradient program: 5-7 min
def test_two_processes_one_device_each(runs):
    single, multi = runs
    assert (int(single["processes"]), int(single["devices"])) == (1, 1)
    assert (int(multi["processes"]), int(multi["devices"])) == (2, 2)


@pytest.mark.heavy  # three processes tracing the gradient program: 5-7 min
def test_same_episodes_and_metrics_as_one_process(runs):
    single, multi = runs
    # episode i is fold_in(key, i) wherever it is sampled: the same numbers, bit for bit
    np.testing.assert_array_equal(multi["q_init"], single["q_init"])
    fields = sorted(k for k in single if k.startswith("metric_"))
    assert len(fields) >= 10
    for k in fields:
        assert multi[k].shape == single[k].shape, k
        assert _rel(single[k], multi[k]) <= REL_TOL, (k, single[k], multi[k])


@pytest.mark.heavy  # three processes tracing the gradient program: 5-7 min
def test_same_gradient_as_one_process(runs):
    single, multi = runs
    assert abs(float(multi["loss"]) - float(single["loss"])) <= REL_TOL * abs(float(single["loss"]))
    keys = sorted(k for k in single if k.startswith("grad_"))
    g1 = np.concatenate([single[k].ravel() for k in keys])
    g2 = np.concatenate([multi[k].ravel() for k in keys])
    assert g1.size == 26 and np.linalg.norm(g1) > 0  # 26 θ of the diagonal Panda parameterization
    assert _rel(g1, g2) <= REL_TOL, (g1, g2)


@pytest.mark.heavy  # two more processes, warm: they load their programs (1-2 min)
def test_a_warm_two_process_run_loads_its_programs_and_gives_the_same_numbers(runs, tmp_path):
    """The same two-process run again, after ``runs``: every process takes the episode,
    sampler and gradient programs from the serialized-program cache that the first run
    wrote (each compiles at its own pace, then a barrier), and the results are those of the
    first run bit for bit (the same compiled program)."""
    _, first = runs
    coordinator = f"127.0.0.1:{_free_port()}"
    procs = []
    for i in (0, 1):
        args = [WORKER, tmp_path / "warm.npz", CACHE_ROOT, coordinator, 2, i]
        procs.append(_start(args, tmp_path / f"warm{i}.log"))
    assert _wait(procs) == [0, 0], _tails(procs)
    for _, log in procs:
        sources = [x for x in log.read_text().splitlines() if " sources " in x]
        assert len(sources) == 1, log.read_text()[-2000:]
        got = dict(kv.split("=") for kv in sources[0].split(" sources ")[1].split())
        assert got == {"episodes-panda": "loaded", "sample-panda": "loaded", "grad-panda": "loaded"}
    with np.load(tmp_path / "warm.npz") as warm:
        assert sorted(warm) == sorted(first)
        for k in first:
            np.testing.assert_array_equal(warm[k], first[k], err_msg=k)


@pytest.mark.heavy  # three processes tracing the gradient program: 5-7 min
def test_cli_simulate_on_two_processes_process_0_writes(runs, tmp_path):
    """The same command on both processes; process 1 is given another --out to show it writes
    nothing. Its episode program is the worker's (same spec, 4 episodes, chunk 4): cached."""
    from distributed_worker import episode_spec

    spec_file = tmp_path / "spec.yaml"
    spec_file.write_text(yaml.safe_dump(episode_spec().to_dict()))
    command = ["simulate", "--spec", str(spec_file), "--episodes", "4", "--chunk-size", "4"]
    procs = _two([*command, "--no-progress"], tmp_path, ("out0", "out1"), "cli")
    rcs = _wait(procs)
    assert rcs == [0, 0], _tails(procs)
    assert not (tmp_path / "out1").exists()
    doc = json.loads((tmp_path / "out0" / "metrics.json").read_text())
    assert doc["meta"]["processes"] == 2 and len(doc["meta"]["devices"]) == 2
    assert doc["aggregate"]["episodes"] == 4
    assert "wrote" in (tmp_path / "cli0.log").read_text()
    assert "wrote" not in (tmp_path / "cli1.log").read_text()


def test_unreachable_coordinator_fails_fast_with_one_line(tmp_path):
    coordinator = f"127.0.0.1:{_free_port()}"  # nobody listens there
    args = _python_module(
        "simulate",
        "--out",
        str(tmp_path / "out"),
        "--episodes",
        "2",
        "--coordinator",
        coordinator,
        "--num-processes",
        "2",
        "--process-id",
        "1",
        "--distributed-timeout",
        "3",
    )
    t0 = time.monotonic()
    p = subprocess.run(
        [sys.executable, *args], cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=120
    )
    elapsed = time.monotonic() - t0
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("nsi-jax: error: --coordinator:"), p.stderr
    assert "not every process joined within 3 s" in lines[0]
    assert elapsed < 60  # 3 s to join + start-up (imports), far from JAX's own 5-minute wait
    assert not (tmp_path / "out").exists()


def _ns(**kw) -> argparse.Namespace:
    base = dict(coordinator=None, num_processes=None, process_id=None, distributed_timeout=60.0)
    return argparse.Namespace(**{**base, **kw})


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (dict(coordinator="localhost"), "--coordinator: expected HOST:PORT"),
        (dict(coordinator="h:99999", num_processes=2, process_id=0), "expected HOST:PORT"),
        (dict(coordinator="h:1234"), "also pass --num-processes N and --process-id I"),
        (dict(coordinator="h:1234", num_processes=2, process_id=2), "--process-id: must be in"),
        (dict(coordinator="h:1234", num_processes=0, process_id=0), "--num-processes: must be"),
        (dict(num_processes=2, process_id=0), "also pass --coordinator"),
        (
            dict(coordinator="h:1", num_processes=2, process_id=0, distributed_timeout=0),
            "--distributed-timeout: must be > 0",
        ),
    ],
)
def test_bad_options_are_refused_before_jax(options, message, monkeypatch):
    monkeypatch.delenv("JAX_COORDINATOR_ADDRESS", raising=False)
    with pytest.raises(ConfigError, match=message.replace("(", r"\(")):
        distributed.spec_from_args(_ns(**options))


def test_one_process_needs_no_distributed_start():
    assert distributed.spec_from_args(_ns()) is None
    assert distributed.spec_from_args(_ns(coordinator="h:1", num_processes=1, process_id=0)) is None
    spec = distributed.spec_from_args(_ns(coordinator="auto"))
    assert spec is not None and spec.coordinator == "auto"


# -- a peer that stops answering (issue 31) ------------------------------------------------

# the survivor must stop within this many seconds of the kill: JAX's heartbeat time-out
# (distributed.HEARTBEAT_TIMEOUT_S = 20 s; a coordinator that is gone: at once) plus its check
# period and this machine's load; the bound
STOP_WITHIN_S = 60


def _kill_when(procs, total: int, victim: int, timeout: float = TIMEOUT_S) -> float:
    """SIGKILL the process group of ``procs[victim]`` once process 0's progress bar shows
    at least one item of ``total`` done and not half of them (mid-run; the bar skips counts
    when items come fast); returns the time of the kill."""
    import re

    t0 = time.monotonic()
    log = procs[0][1]
    bar = re.compile(rf"\| *(\d+)/{total} \[")

    def mid_run() -> bool:
        done = [int(x) for x in bar.findall(log.read_text(errors="replace"))]
        return any(0 < d <= total // 2 for d in done)

    while not mid_run():
        if time.monotonic() - t0 > timeout or any(p.poll() is not None for p, _ in procs):
            pytest.fail(f"no progress bar mid-run (of {total}):\n" + _tails(procs))
        time.sleep(0.1)
    os.killpg(procs[victim][0].pid, signal.SIGKILL)
    return time.monotonic()


def _survivor(procs, victim: int, t_kill: float) -> tuple[int, float, list[str]]:
    """Exit status, seconds from the kill to its exit, and the log lines of the survivor."""
    p, log = procs[1 - victim]
    try:
        p.wait(STOP_WITHIN_S + 60)
    except subprocess.TimeoutExpired:
        pass
    elapsed = time.monotonic() - t_kill
    _wait(procs, timeout=1)
    return p.returncode, elapsed, log.read_text(errors="replace").replace("\r", "\n").splitlines()


def _two(command: list[str], tmp_path: Path, outs: tuple[str, str], tag: str) -> list:
    coordinator = f"127.0.0.1:{_free_port()}"
    procs = []
    for i in (0, 1):
        args = _python_module(
            *command,
            "--out",
            str(tmp_path / outs[i]),
            "--coordinator",
            coordinator,
            "--num-processes",
            "2",
            "--process-id",
            str(i),
        )
        procs.append(_start(args, tmp_path / f"{tag}{i}.log"))
    return procs


def _assert_one_line_of_ours(lines: list[str], pattern: str, elapsed: float, rc: int) -> None:
    import re

    ours = [x for x in lines if x.startswith("nsi-jax: error:")]
    assert len(ours) == 1 and re.fullmatch(pattern, ours[0]), lines[-8:]
    assert rc == 2, lines[-8:]
    assert elapsed < STOP_WITHIN_S, elapsed
    # JAX's fatal log (its C++ stack trace) is held back, no Python traceback either
    text = "\n".join(lines)
    assert "Check failure" not in text and "Traceback" not in text and " @ 0x" not in text


@pytest.mark.heavy  # two processes, the suite's cached episode program (4 episodes, 0.1 s)
@pytest.mark.parametrize("victim", [1, 0])
def test_killed_peer_stops_simulate_with_one_line(tmp_path, victim):
    """One of two ``simulate`` processes killed mid-run (SIGKILL of its whole group: a host
    that dies): the other stops within STOP_WITHIN_S with one line naming the dead process
    and the chunk, exit 2, and process 0 writes nothing. Killing process 1 leaves process 0
    to JAX's heartbeat; killing process 0 takes the coordination service with it."""
    from distributed_worker import episode_spec

    spec_file = tmp_path / "spec.yaml"
    spec_file.write_text(yaml.safe_dump(episode_spec().to_dict()))
    # 150 chunks of the worker's cached 4-episode program: over ten seconds of running after
    # the compile (measured 4,700 env-steps/s on 2 cores), so the kill lands mid-run
    command = ["simulate", "--spec", str(spec_file), "--episodes", "600", "--chunk-size", "4"]
    procs = _two(command, tmp_path, ("out0", "out1"), "kill")
    t_kill = _kill_when(procs, 600, victim)
    rc, elapsed, lines = _survivor(procs, victim, t_kill)
    _assert_one_line_of_ours(
        lines,
        rf"nsi-jax: error: process {victim} of 2 stopped answering during simulate chunk "
        rf"\d+/150 \(.*\); this process \({1 - victim}\) stopped too",
        elapsed,
        rc,
    )
    assert not (tmp_path / "out0").is_dir() or not any((tmp_path / "out0").iterdir())
    assert not (tmp_path / "out1").exists()


@pytest.mark.heavy  # three two-process tunes of the worker's problem (its XLA programs cached)
def test_killed_peer_stops_tune_and_resume_gives_the_uninterrupted_result(tmp_path):
    """Two ``tune`` processes, process 1 killed after step 2 of 4: process 0 stops with one
    line naming it and the step and saying how to resume; ``--resume`` where process 1 sees
    no checkpoint is refused in one line on both (exit 2); resumed on both, the gains file is
    byte for byte the uninterrupted run's (a resumed run replays the same minibatches on the
    same device count)."""
    from distributed_worker import N_EPISODES, episode_spec

    spec_file = tmp_path / "spec.yaml"
    spec_file.write_text(yaml.safe_dump(episode_spec().to_dict()))
    n = str(N_EPISODES)
    command = ["tune", "--spec", str(spec_file), "--steps", "4", "--eval-every", "1"]
    command += ["--batch", n, "--heldout", n]
    full = _two(command, tmp_path, ("full", "full"), "full")
    assert _wait(full) == [0, 0], _tails(full)

    procs = _two(command, tmp_path, ("cut", "cut"), "cut")
    t_kill = _kill_when(procs, 4, 1)
    rc, elapsed, lines = _survivor(procs, 1, t_kill)
    _assert_one_line_of_ours(
        lines,
        r"nsi-jax: error: process 1 of 2 stopped answering during tune .*step [2-4]/4.*; "
        r"this process \(0\) stopped too; the checkpoint in '.*cut' holds the last evaluated "
        r"step: resume with: nsi-jax .* --resume",
        elapsed,
        rc,
    )
    assert not (tmp_path / "cut" / "gains.yaml").exists()

    unseen = _two([*command, "--resume"], tmp_path, ("cut", "elsewhere"), "unseen")
    assert _wait(unseen) == [2, 2], _tails(unseen)
    for _, log in unseen:
        ours = [x for x in log.read_text().splitlines() if x.startswith("nsi-jax: error:")]
        assert len(ours) == 1 and "--resume: process 1 of 2 cannot see" in ours[0], ours

    resumed = _two([*command, "--resume"], tmp_path, ("cut", "cut"), "resumed")
    assert _wait(resumed) == [0, 0], _tails(resumed)
    full_gains = (tmp_path / "full" / "gains.yaml").read_bytes()
    assert (tmp_path / "cut" / "gains.yaml").read_bytes() == full_gains


# JAX's own log when its coordination service stops a process (jax 0.10, abridged)
_HEARTBEAT_LOG = b"""E1221 23:28:00.735173    6433 coordination_service.cc:1549] [1063] Use error \
polling to propagate the following error to all tasks: UNAVAILABLE: The following tasks are \
unhealthy (stopped sending heartbeats):
1
The tasks have crashed. Check the task logs for an earlier error.
F1221 23:28:00.735574    6444 client.h:80] Terminating process because the JAX distributed \
service detected fatal errors. This most likely indicates that another task died
*** Check failure stack trace: ***
    @     0x7f5264040634  absl::lts_20260107::log_internal::LogMessage::SendToLog()
"""
_COORDINATOR_GONE_LOG = b"""E1221 23:28:15.109856    6862 coordination_service_agent.cc:289] \
Polled an error from coordination service (this can be an error from this or another task).
F1221 23:28:15.109892    6862 client.h:80] Terminating process because the JAX distributed \
service detected fatal errors. This most likely indicates that another task died
:UNKNOWN:Error received from peer  {grpc_status:14, grpc_message:"Socket closed"}
"""


@pytest.mark.parametrize(
    ("log", "me", "peer", "why"),
    [
        (_HEARTBEAT_LOG, 0, "process 1 of 2", "no heartbeat for 20 s"),
        (_COORDINATOR_GONE_LOG, 1, "process 0 of 2", "its coordination service is gone"),
    ],
)
def test_the_parents_line_names_the_peer_from_jaxs_log(log, me, peer, why):
    spec = distributed.ProcessSpec("127.0.0.1:1234", 2, me)
    line = distributed._peer_line(spec, log, "simulate chunk 3/8")
    assert line == (
        f"{peer} stopped answering during simulate chunk 3/8 ({why}); this process ({me}) "
        "stopped too"
    )


def test_relay_passes_output_through_and_holds_jaxs_fatal_log():
    """What the child prints reaches the terminal as it comes (a progress bar's \\r updates
    too); from JAX's first error line on, the rest is held back (the parent drops it when
    JAX stopped the child)."""
    import io

    r, w = os.pipe()
    ours = b"nsi-jax simulate: robot=panda\n\rsimulating:  50%|##| 2/4"
    os.write(w, ours + b"\nnsi-jax: error: x\n" + _HEARTBEAT_LOG)
    os.close(w)
    out = io.BytesIO()
    with os.fdopen(r, "rb") as src:
        held, told, mid_line = distributed._relay(src, out)
    assert out.getvalue() == ours + b"\nnsi-jax: error: x\n"
    assert held == _HEARTBEAT_LOG and told and not mid_line


def test_relay_says_when_a_progress_bar_left_the_line_open():
    """JAX's fatal log right after a progress bar's update (which has no newline), arriving
    in one read or two: the log is held back from its first character, the relay says the
    line was left open, and the parent starts its error line on a line of its own (CI saw
    the survivor's error line glued to the bar)."""
    import io

    bar = b"nsi-jax simulate: robot=panda\n\rsimulating:   1%|  | 2/150 [00:01<01:00]"
    for pieces in ([bar + _HEARTBEAT_LOG], [bar, _HEARTBEAT_LOG]):
        r, w = os.pipe()
        out = io.BytesIO()
        with os.fdopen(r, "rb") as src:
            for piece in pieces:
                os.write(w, piece)
            os.close(w)
            held, told, mid_line = distributed._relay(src, out)
        assert out.getvalue() == bar and held == _HEARTBEAT_LOG, len(pieces)
        assert mid_line and not told
