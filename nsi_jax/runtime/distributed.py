"""Several processes (hosts) as one run, through JAX's own machinery (``jax.distributed``).

Every process calls :func:`initialize` before anything touches JAX; then ``jax.devices()``
lists the devices of all processes and the engine builds each chunk of episodes as ONE global
array (episode axis sharded over every device) from the episodes each process samples for its
own devices (:func:`shard_from_local`; episode i is still ``fold_in(key, i)``, so a result does
not depend on how the episodes are split). Results come back to every process with one
all-gather per chunk (:func:`gather`, the jitted equivalent of
``multihost_utils.process_allgather`` for a whole pytree). Only process 0 writes files
(:func:`is_writer`). On one process none of this runs: the engine's single-process path is
unchanged.

CPU clusters use Gloo collectives (``jax_cpu_collectives_implementation = "gloo"``, set here).
``initialize`` is bounded in time: a process that cannot reach the coordinator, or a
coordinator whose peers do not all join, fails with one :class:`DistributedError` line within
``timeout_s`` instead of JAX's abort after its own deadline.

A peer that dies fails the others fast (:func:`setup`): JAX's coordination service notices a
process that stopped sending heartbeats within :data:`HEARTBEAT_TIMEOUT_S` (a coordinator that
is gone: at once) and aborts every other process from a C++ thread (SIGABRT, a stack trace,
nothing Python can catch). So the command line runs its work in a child process and stays its
parent: it hides JAX's fatal log, and says in one line which process stopped answering and what
this one was doing (:func:`doing`, recorded by the engine per chunk and the tuner per step),
with exit status 2. Barriers wait at most a time that scales with the work between them
(:func:`barrier_timeout_s`), not half an hour.

Command line (``nsi-jax simulate|tune``, :func:`nsi_jax.cli.options.add_distributed_args`):
``--coordinator HOST:PORT --num-processes N --process-id I`` on every process, or
``--coordinator auto`` to let ``jax.distributed.initialize`` detect a cluster (Slurm, Open MPI,
Kubernetes, Cloud TPU).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import math
import os
import re
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ..errors import ConfigError, DistributedError

DEFAULT_TIMEOUT_S = 60.0
# a process silent this long is dead for JAX's coordination service, which then stops every
# other process (the heartbeats come from a C++ thread: a long compile or trace does not stop
# them) [s]
HEARTBEAT_TIMEOUT_S = 20
# a barrier waits for the others' compiles (a cold one: minutes on a small machine) and their
# share of the work: at least BARRIER_FLOOR_S, and BARRIER_FACTOR times what this process took
# since the previous barrier (the same work on as many devices); a dead process is caught by
# the heartbeat long before [s]
BARRIER_FLOOR_S = 300.0
BARRIER_FACTOR = 4.0
AUTO = "auto"


@dataclasses.dataclass(frozen=True)
class ProcessSpec:
    """Where this process sits in a multi-process run.

    coordinator: ``"HOST:PORT"`` of process 0's coordination service, or ``"auto"`` (cluster
    auto-detection; then num_processes / process_id may be None). timeout_s: how long
    :func:`initialize` waits for every process to join [s].
    """

    coordinator: str
    num_processes: int | None
    process_id: int | None
    timeout_s: float = DEFAULT_TIMEOUT_S

    def __post_init__(self):
        if self.coordinator != AUTO:
            parse_address(self.coordinator)
            if self.num_processes is None or self.process_id is None:
                raise ConfigError(
                    "--coordinator: also pass --num-processes N and --process-id I (or "
                    "--coordinator auto on a cluster that JAX detects)"
                )
        n, i = self.num_processes, self.process_id
        if n is not None and n < 1:
            raise ConfigError(f"--num-processes: must be >= 1, got {n}")
        if i is not None and (i < 0 or (n is not None and i >= n)):
            raise ConfigError(f"--process-id: must be in [0, {n}) for {n} processes, got {i}")
        if not (self.timeout_s > 0 and math.isfinite(self.timeout_s)):
            raise ConfigError(f"--distributed-timeout: must be > 0 seconds, got {self.timeout_s}")


def parse_address(text: str) -> tuple[str, int]:
    """``"HOST:PORT"`` -> (host, port); ConfigError naming ``--coordinator`` otherwise."""
    host, sep, port = str(text).rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(
            f"--coordinator: expected HOST:PORT (e.g. 10.0.0.1:23456) or 'auto', got {text!r}"
        )
    return host, int(port)


# -- command line --------------------------------------------------------------------------


def spec_from_args(args: argparse.Namespace) -> ProcessSpec | None:
    """The :class:`ProcessSpec` of the command line, or None for a single-process run.
    Needs no jax (bad options fail in milliseconds)."""
    coordinator = getattr(args, "coordinator", None)
    n, i = getattr(args, "num_processes", None), getattr(args, "process_id", None)
    if coordinator is None and (n is not None or i is not None):
        coordinator = os.environ.get("JAX_COORDINATOR_ADDRESS")
        if not coordinator:
            raise ConfigError(
                "--num-processes/--process-id: also pass --coordinator HOST:PORT (process 0's "
                "address)"
            )
    timeout = getattr(args, "distributed_timeout", DEFAULT_TIMEOUT_S)
    if not (math.isfinite(timeout) and timeout > 0):  # checked alone too: one process ignores it
        raise ConfigError(f"--distributed-timeout: must be > 0 seconds, got {timeout}")
    if coordinator is None:
        return None
    spec = ProcessSpec(coordinator, n, i, timeout)
    return None if spec.num_processes == 1 else spec


# -- start-up ------------------------------------------------------------------------------


def initialize(spec: ProcessSpec) -> None:
    """``jax.distributed.initialize`` for ``spec`` (Gloo collectives on CPU), bounded in time.

    Call it before anything touches JAX (the first array or compile). Raises
    :class:`DistributedError` (one line) when JAX has already started, when initialization
    fails, or when not every process has joined within ``spec.timeout_s``; in that last case
    JAX's own client may abort the process later, so the command line exits at once (status 2)
    through :func:`exit_on_timeout`.
    """
    import jax

    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    # not used here; its poll would log the coordinator's loss next to our line
    jax.config.update("jax_enable_preemption_service", False)
    kwargs: dict[str, Any] = {
        "initialization_timeout": int(spec.timeout_s) + 30,
        "heartbeat_timeout_seconds": HEARTBEAT_TIMEOUT_S,
    }
    if spec.coordinator != AUTO:
        kwargs.update(
            coordinator_address=spec.coordinator,
            num_processes=spec.num_processes,
            process_id=spec.process_id,
        )
    else:
        kwargs.update(num_processes=spec.num_processes, process_id=spec.process_id)
    outcome: dict[str, BaseException] = {}

    def run():
        try:
            jax.distributed.initialize(**kwargs)
        except BaseException as e:  # reported by the caller's thread
            outcome["error"] = e

    worker = threading.Thread(target=run, name="jax.distributed.initialize", daemon=True)
    worker.start()
    worker.join(spec.timeout_s)
    where = _where(spec)
    if worker.is_alive():
        raise DistributedTimeout(
            f"--coordinator: {where}: not every process joined within "
            f"{spec.timeout_s:g} s; start the same command on every process with the same "
            "--coordinator and --num-processes, check the host, port and firewall, or raise "
            "--distributed-timeout"
        )
    if "error" in outcome:
        e = outcome["error"]
        text = " ".join(str(e).split())
        if "before any JAX" in text:
            text = "JAX had already started in this process; initialize first"
        raise DistributedError(f"--coordinator: {where}: {type(e).__name__}: {text[:300]}") from e
    _LAST_BARRIER["t"] = time.monotonic()


class DistributedTimeout(DistributedError):
    """Not every process joined in time (the process should exit at once: see
    :func:`exit_on_timeout`)."""


def exit_on_timeout(error: DistributedError, prog: str = "nsi-jax") -> None:
    """After a :class:`DistributedTimeout`, print the one-line error and leave at once with
    status 2 (``os._exit``: JAX's half-connected client would otherwise abort the process when
    its own deadline passes). Other errors return and are raised as usual."""
    if isinstance(error, DistributedTimeout):
        import sys

        print(f"{prog}: error: {' '.join(str(error).split())}", file=sys.stderr, flush=True)
        os._exit(2)


def _where(spec: ProcessSpec) -> str:
    who = "" if spec.process_id is None else f"process {spec.process_id}"
    total = "" if spec.num_processes is None else f" of {spec.num_processes}"
    return f"{spec.coordinator} ({who}{total})" if who else spec.coordinator


def setup(spec: ProcessSpec, after_failure: Callable[[], str] | None = None) -> None:
    """For a command: run the rest of it in a supervised child process (:func:`supervise`;
    this process then never returns), and there :func:`initialize`, with the one-line error
    and exit status 2 at once on a time-out (:func:`exit_on_timeout`); other failures raise
    DistributedError. ``after_failure()``: what the parent adds to its line when a peer
    stopped answering (e.g. how to resume)."""
    supervise(spec, after_failure)
    try:
        initialize(spec)
    except DistributedTimeout as e:
        exit_on_timeout(e)


# -- a peer that stops answering -----------------------------------------------------------

SUPERVISE = {"command_line": False}  # set by nsi_jax.cli.main: parsed from sys.argv
_CHILD_ENV = "NSI_JAX_DISTRIBUTED_STATUS"  # set in the child: the file its activity goes to
_ACTIVITY = {"context": "", "doing": "start-up"}
# JAX's fatal output when the coordination service stops this process: its glog lines (and
# what follows them) are held back while the child runs, and dropped if it was stopped so
# the head of one of JAX's (absl) error or fatal log lines: "F1221 23:28:00.735574    6444 "
_GLOG_START = re.compile(rb"[EF]\d{4} \d\d:\d\d:\d\d\.\d+ +\d+ ")
# what the service logs when a peer is gone (this process may then fail on its own first,
# e.g. a barrier that the service failed: the parent still names the peer)
_PEER_GONE = re.compile(
    rb"Terminating process because the JAX distributed service detected fatal errors"
    rb"|stopped sending heartbeats|Task \d+ heartbeat timeout"
)


def doing(what: str) -> None:
    """Record what this process is doing (e.g. "simulate chunk 3/8"), for the line its
    parent prints if a peer stops answering. No-op outside a supervised child."""
    _ACTIVITY["doing"] = what
    _write_activity()


@contextlib.contextmanager
def context(what: str):
    """Prefix :func:`doing`'s records with ``what`` (e.g. "tune step 4/10") inside."""
    before = dict(_ACTIVITY)
    _ACTIVITY.update(context=what, doing="")
    _write_activity()
    try:
        yield
    finally:
        _ACTIVITY.update(before)


def activity() -> str:
    c, d = _ACTIVITY["context"], _ACTIVITY["doing"]
    return f"{c} ({d})" if c and d else c or d


def _write_activity() -> None:
    path = os.environ.get(_CHILD_ENV)
    if path:
        tmp = f"{path}.tmp"
        with open(tmp, "w") as f:
            f.write(activity())
        os.replace(tmp, path)


def supervise(spec: ProcessSpec, after_failure: Callable[[], str] | None = None) -> None:
    """Run this command line again as a child process and leave with its exit status; in
    the child (or where ``sys.orig_argv`` is missing), return at once.

    The child's stderr passes through, except JAX's fatal log when the coordination service
    stopped it (a peer stopped answering): then this process prints one line naming the
    peer (from that log) and what the child was doing (:func:`doing`), plus
    ``after_failure()``, and exits with status 2. The child leaves within a second when this
    process dies (``kill -9`` of the visible process stops the work too); SIGINT reaches both
    (a terminal's Ctrl-C goes to the whole group: the child handles it), SIGTERM is passed on.
    """
    import signal
    import subprocess
    import sys
    import tempfile

    if os.environ.get(_CHILD_ENV):
        _watch_parent(int(os.environ.get(_CHILD_ENV + "_PARENT", "0")))
        return
    argv = getattr(sys, "orig_argv", None)
    if not argv or not SUPERVISE["command_line"]:
        return  # e.g. main() called in-process: there is no command line to run again
    fd, status = tempfile.mkstemp(prefix="nsi_jax_activity_")
    os.close(fd)
    env = dict(os.environ, **{_CHILD_ENV: status, _CHILD_ENV + "_PARENT": str(os.getpid())})
    sys.stdout.flush()
    child = subprocess.Popen(argv, env=env, stderr=subprocess.PIPE)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, lambda sig, frame: child.send_signal(sig))
    held, told, mid_line = _relay(child.stderr, sys.stderr.buffer)
    rc = child.wait()
    try:
        with open(status) as f:
            what = f.read().strip() or "start-up"
    except OSError:
        what = "start-up"
    finally:
        for p in (status, status + ".tmp"):
            with contextlib.suppress(OSError):
                os.remove(p)
    if told and rc != 0:  # the child said why in its own line (then JAX may have stopped it)
        os._exit(rc if rc > 0 else 2)
    if rc < 0 or (rc > 0 and _PEER_GONE.search(held)):
        if _PEER_GONE.search(held):
            line = _peer_line(spec, held, what)
        else:
            who = "" if spec.process_id is None else f" ({spec.process_id})"
            line = f"this process{who} was ended by signal {-rc} during {what}"
        if after_failure is not None:
            with contextlib.suppress(Exception):
                line += f"; {after_failure()}"
        # a progress bar's last update has no newline: the error line starts a line of its own
        print(f"{chr(10) if mid_line else ''}nsi-jax: error: {line}", file=sys.stderr, flush=True)
        os._exit(2)
    sys.stderr.buffer.write(held)
    sys.stderr.flush()
    os._exit(rc)


def _relay(src, dst) -> tuple[bytes, bool, bool]:
    """Copy ``src`` to ``dst`` as it comes (progress bars too), holding back everything from
    the first of JAX's error or fatal log lines on; returns what was held, whether a line
    ``nsi-jax: error: ...`` went through, and whether ``dst`` was left mid-line (a progress
    bar's update written without its newline)."""
    held, partial, told, mid_line = bytearray(), b"", False, False
    while chunk := os.read(src.fileno(), 65536):
        if held:
            held += chunk
            continue
        lines = (partial + chunk).split(b"\n")
        partial = lines.pop()
        for i, line in enumerate(lines):
            start = _GLOG_START.search(line)
            if start:  # JAX's log from here on (it may follow a bar's update on its line)
                if start.start():
                    dst.write(line[: start.start()])
                    mid_line = True
                held += b"\n".join([line[start.start() :], *lines[i + 1 :]]) + b"\n" + partial
                break
            dst.write(line + b"\n")
            mid_line = False
            told = told or line.startswith(b"nsi-jax: error:")
        else:
            if partial and not partial[:1].isupper() and not _GLOG_START.search(partial):
                dst.write(partial)  # a progress bar's \r update
                partial, mid_line = b"", True
        dst.flush()
    return bytes(held) + (partial if not held else b""), told, mid_line


def _peer_line(spec: ProcessSpec, log: bytes, what: str) -> str:
    """ "process P of N stopped answering during WHAT; this process (I) stopped too"."""
    text = log.decode(errors="replace")
    me, n = spec.process_id, spec.num_processes
    found = re.search(r"stopped sending heartbeats\):\s*([\d,\s]+?)\s*The tasks", text)
    found = found or re.search(r"Task (\d+) heartbeat timeout", text)
    why = f"no heartbeat for {HEARTBEAT_TIMEOUT_S} s"
    if found:
        peers = ", ".join(x for x in re.split(r"[,\s]+", found.group(1)) if x)
    elif me not in (None, 0):
        peers, why = "0", "its coordination service is gone"
    else:
        peers, why = "another process", "JAX's coordination service stopped this one"
    who = f"process {peers}" if peers[:1].isdigit() else peers
    total = f" of {n}" if n is not None else ""
    self_ = f" ({me})" if me is not None else ""
    return f"{who}{total} stopped answering during {what} ({why}); this process{self_} stopped too"


_PEER_LOST = ("Gloo", "Connection closed by peer", "Connection reset", "UNAVAILABLE")


def wait_if_peer_lost(error: BaseException) -> None:
    """After ``error`` in a supervised child of a several-process run: when it reads like a
    collective whose peer is gone (Gloo's "connection closed by peer"), wait for JAX's
    coordination service to stop this process (it names the peer, and the parent says so),
    at most the heartbeat time-out and 15 s more; then, or at once for any other error,
    return (the caller reports ``error``)."""
    text = str(error)
    if os.environ.get(_CHILD_ENV) and any(k in text for k in _PEER_LOST):
        time.sleep(HEARTBEAT_TIMEOUT_S + 15)


def _watch_parent(parent: int) -> None:
    """In the child: leave at once (status 2) when the supervising parent is gone."""
    if parent <= 0:
        return

    def watch():
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(2)

    threading.Thread(target=watch, name="nsi_jax parent watch", daemon=True).start()


# -- who am I ------------------------------------------------------------------------------


def started() -> bool:
    """True once :func:`initialize` (or ``jax.distributed.initialize``) has run in this
    process; imports nothing."""
    import sys

    if "jax" not in sys.modules:
        return False
    from jax._src import distributed as jax_distributed

    return jax_distributed.global_state.client is not None


def process_count() -> int:
    """Number of processes of the run (1 without :func:`initialize`)."""
    import jax

    return jax.process_count()


def is_multiprocess() -> bool:
    return process_count() > 1


def is_writer() -> bool:
    """True on the process that writes outputs and checkpoints (process 0)."""
    import jax

    return jax.process_index() == 0


# -- global arrays -------------------------------------------------------------------------


def shard_from_local(make_part: Callable, n: int, sharding) -> Any:
    """A global pytree of leading size ``n`` sharded by ``sharding``, built from this
    process's parts only.

    ``make_part(start, stop)`` returns the pytree of rows ``start:stop`` (e.g. the episodes of
    those indices); it is called once per device of this process, for that device's rows, and
    the parts become shards of global arrays (``jax.make_array_from_single_device_arrays``).
    Typed PRNG key leaves are allowed.
    """
    import jax

    index_map = sharding.addressable_devices_indices_map((n,))
    devices, parts = [], []
    for device, index in index_map.items():
        rows = index[0]
        start, stop, _ = rows.indices(n)
        devices.append(device)
        parts.append(jax.device_put(make_part(start, stop), device))
    treedef = jax.tree.structure(parts[0])
    leaves = [jax.tree.leaves(p) for p in parts]
    out = []
    for j in range(treedef.num_leaves):
        shards = [leaf[j] for leaf in leaves]
        shape = (n, *shards[0].shape[1:])
        out.append(jax.make_array_from_single_device_arrays(shape, sharding, shards))
    return jax.tree.unflatten(treedef, out)


def replicate(tree: Any, mesh) -> Any:
    """``tree`` as global arrays replicated on every device of ``mesh``, each process giving
    its own copy of the same values (leaves already global are left as they are). No
    collective: unlike ``jax.device_put`` of host data, which all-gathers every leaf to check
    that the processes agree."""
    import jax
    import numpy as np
    from jax.sharding import NamedSharding, PartitionSpec

    rep = NamedSharding(mesh, PartitionSpec())

    def put(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            return x
        host = np.asarray(x)
        return jax.make_array_from_callback(host.shape, rep, lambda index: host[index])

    return jax.tree.map(put, tree)


def barrier_timeout_s(own_s: float) -> float:
    """How long a barrier waits for the others, given that this process took ``own_s``
    seconds since the previous one: ``max(BARRIER_FLOOR_S, BARRIER_FACTOR * own_s)``."""
    return max(BARRIER_FLOOR_S, BARRIER_FACTOR * own_s)


def barrier(name: str, timeout_s: float | None = None) -> None:
    """Wait until every process has reached the barrier ``name`` (the coordination service's,
    not a collective: no Gloo time-out however long the others take), at most ``timeout_s``
    (default :func:`barrier_timeout_s` of this process's time since its previous barrier).
    No-op on one process."""
    from jax._src import distributed as jax_distributed

    client = jax_distributed.global_state.client
    if client is None or not is_multiprocess():
        return
    now = time.monotonic()
    if timeout_s is None:
        timeout_s = barrier_timeout_s(now - _LAST_BARRIER.get("t", now))
    _BARRIERS[name] = _BARRIERS.get(name, 0) + 1
    try:
        client.wait_at_barrier(f"nsi_jax/{name}/{_BARRIERS[name]}", int(timeout_s * 1000))
    except Exception as e:
        text = " ".join(str(e).split())[:300]
        raise DistributedError(
            f"process {jax_index()}: the other processes did not reach '{name}' within "
            f"{timeout_s:g} s during {activity()} ({text}); see their output"
        ) from e
    _LAST_BARRIER["t"] = time.monotonic()


_BARRIERS: dict[str, int] = {}
_LAST_BARRIER: dict[str, float] = {}


def check_same_file(option: str, path: Path, fix: str) -> None:
    """Every process reads ``path`` (e.g. ``--resume``'s checkpoint): refuse with one
    :class:`ConfigError` line on every process when one of them cannot see it or sees other
    bytes than process 0. Goes through the coordination service's key-value store (no
    collective, nothing to compile). No-op on one process."""
    import hashlib

    from jax._src import distributed as jax_distributed

    client = jax_distributed.global_state.client
    if client is None or not is_multiprocess():
        return
    try:
        mine = hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError:
        mine = "missing"
    key = f"nsi_jax/file/{option}"  # not the path: each process names its own
    n = process_count()
    wait_s = barrier_timeout_s(0.0)
    try:
        client.key_value_set(f"{key}/{jax_index()}", mine)
        seen = [client.blocking_key_value_get(f"{key}/{i}", int(wait_s * 1000)) for i in range(n)]
    except Exception as e:
        raise DistributedError(
            f"{option}: process {jax_index()} of {n}: the other processes did not say within "
            f"{wait_s:g} s whether they see '{path}'; see their output"
        ) from e
    barrier(f"file {option}")  # every process has read every answer before any one leaves
    missing = [i for i in range(n) if seen[i] == "missing"]
    if missing:
        who = ", ".join(map(str, missing))
        raise ConfigError(f"{option}: process {who} of {n} cannot see '{path}'; {fix}")
    other = [i for i in range(n) if seen[i] != seen[0]]
    if other:
        raise ConfigError(
            f"{option}: process {', '.join(map(str, other))} of {n} sees another '{path}' "
            f"than process 0 (other bytes); {fix}"
        )


def jax_index() -> int:
    import jax

    return jax.process_index()


def run_together(jitted: Callable, *args) -> Any:
    """``jitted(*args)`` on every process at the same moment: compiled (or loaded from the
    persistent cache; a :class:`nsi_jax.runtime.program_cache.CachedProgram` from its folder) here
    first, at this process's own pace, then a :func:`barrier`, then run. Programs with
    collectives (a reduction over the episodes of every process) then start together, so the
    first one never meets Gloo's 30 s rendezvous time-out while another process is still
    compiling."""
    import jax

    prepare = getattr(jitted, "prepare", None)
    if prepare is not None:  # a CachedProgram: loaded from its folder (or traced) and compiled
        run = prepare(*args)
        barrier(getattr(jitted, "name", "program"))
        return run(args)
    leaves, treedef = jax.tree.flatten(args)
    sig = (treedef, tuple((x.shape, str(x.dtype), str(x.sharding)) for x in leaves))
    per_fn = _COMPILED.setdefault(id(jitted), (jitted, {}))[1]
    compiled = per_fn.get(sig)
    if compiled is None:
        compiled = per_fn[sig] = jitted.lower(*args).compile()
    barrier(getattr(jitted, "__name__", "program"))
    return compiled(*args)


_COMPILED: dict[int, tuple[Callable, dict]] = {}


def gather(tree: Any, mesh) -> Any:
    """Every leaf of a global pytree as a host numpy array on every process (one jitted
    all-gather for the whole tree; typed PRNG keys come back as their key data)."""
    import jax
    import numpy as np

    return jax.tree.map(np.asarray, run_together(_gather_program(mesh), tree))


@functools.lru_cache(maxsize=8)
def _gather_program(mesh):
    import jax
    import jax.numpy as jnp
    from jax.sharding import NamedSharding, PartitionSpec

    def data(x):
        return jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x

    return jax.jit(
        lambda t: jax.tree.map(data, t), out_shardings=NamedSharding(mesh, PartitionSpec())
    )


def finish(ok: bool) -> None:
    """End of a command on every process: process 0, done writing, lets the others go (a
    barrier and one broadcast). Where process 0 failed (``ok`` False) it leaves at once
    instead: the others may have failed too (an input every process refuses) or wait for it,
    and they see it gone (:func:`supervise`). On the other processes, raises
    :class:`DistributedError` when process 0 said it failed. No-op on one process."""
    if not is_multiprocess() or (not ok and is_writer()):
        return
    import numpy as np
    from jax.experimental import multihost_utils

    barrier("finish")
    status = int(multihost_utils.broadcast_one_to_all(np.int32(0 if ok else 1)))
    if status and not is_writer():
        raise DistributedError("process 0 failed (see its output); this process stops too")
