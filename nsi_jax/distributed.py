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

Command line (``nsi-jax simulate|tune``, :func:`add_cli_args`): ``--coordinator HOST:PORT
--num-processes N --process-id I`` on every process, or ``--coordinator auto`` to let
``jax.distributed.initialize`` detect a cluster (Slurm, Open MPI, Kubernetes, Cloud TPU).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import os
import threading
from collections.abc import Callable
from typing import Any

from .errors import ConfigError, DistributedError

DEFAULT_TIMEOUT_S = 60.0
BARRIER_TIMEOUT_S = 1800.0  # how long a process waits for the others' compiles [s]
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
        if not self.timeout_s > 0:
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


def add_cli_args(parser: argparse.ArgumentParser) -> None:
    """``--coordinator``, ``--num-processes``, ``--process-id``, ``--distributed-timeout``."""
    g = parser.add_argument_group(
        "several processes (jax.distributed; run the same command on every process)"
    )
    g.add_argument(
        "--coordinator",
        default=None,
        help="HOST:PORT of process 0 (it listens there), or 'auto' to let JAX detect the "
        "cluster (Slurm, Open MPI, ...); default: $JAX_COORDINATOR_ADDRESS with the two "
        "options below, else one process",
    )
    g.add_argument("--num-processes", type=int, default=None, help="number of processes N")
    g.add_argument("--process-id", type=int, default=None, help="this process, 0 .. N-1")
    g.add_argument(
        "--distributed-timeout",
        type=float,
        default=DEFAULT_TIMEOUT_S,
        help=f"seconds to wait for every process to join ({DEFAULT_TIMEOUT_S:g})",
    )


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
    if coordinator is None:
        return None
    timeout = getattr(args, "distributed_timeout", DEFAULT_TIMEOUT_S)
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
    kwargs: dict[str, Any] = {"initialization_timeout": int(spec.timeout_s) + 30}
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


def setup(spec: ProcessSpec) -> None:
    """For a command: :func:`initialize`, and on a time-out the one-line error and exit
    status 2 at once (:func:`exit_on_timeout`); other failures raise DistributedError."""
    try:
        initialize(spec)
    except DistributedTimeout as e:
        exit_on_timeout(e)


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


def barrier(name: str, timeout_s: float = BARRIER_TIMEOUT_S) -> None:
    """Wait until every process has reached the barrier ``name`` (the coordination service's,
    not a collective: no Gloo time-out however long the others take). No-op on one process."""
    from jax._src import distributed as jax_distributed

    client = jax_distributed.global_state.client
    if client is None or not is_multiprocess():
        return
    _BARRIERS[name] = _BARRIERS.get(name, 0) + 1
    try:
        client.wait_at_barrier(f"nsi_jax/{name}/{_BARRIERS[name]}", int(timeout_s * 1000))
    except Exception as e:
        text = " ".join(str(e).split())[:300]
        raise DistributedError(
            f"process {jax_index()}: the other processes did not reach '{name}' within "
            f"{timeout_s:g} s ({text}); see their output"
        ) from e


_BARRIERS: dict[str, int] = {}


def jax_index() -> int:
    import jax

    return jax.process_index()


def run_together(jitted: Callable, *args) -> Any:
    """``jitted(*args)`` on every process at the same moment: compiled (or loaded from the
    persistent cache) here first, at this process's own pace, then a :func:`barrier`, then
    run. Programs with collectives (a reduction over the episodes of every process) then start
    together, so the first one never meets Gloo's 30 s rendezvous time-out while another
    process is still compiling."""
    import jax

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
    """End of a command on every process: process 0 tells the others whether it succeeded
    (one broadcast; it also keeps them until process 0 is done writing). On the other
    processes, raises :class:`DistributedError` when process 0 failed. No-op on one process."""
    if not is_multiprocess():
        return
    import numpy as np
    from jax.experimental import multihost_utils

    barrier("finish")
    status = int(multihost_utils.broadcast_one_to_all(np.int32(0 if ok else 1)))
    if status and not is_writer():
        raise DistributedError("process 0 failed (see its output); this process stops too")
