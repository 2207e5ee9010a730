"""Benchmark: our batched closed loop vs raw ``mjx.step`` vs the numpy + MuJoCo C loop, one process.

``nsi-jax bench sim [--batch 1024] [--steps 1000] [--memory-episodes 4096] [--skip-memory]``

On the Panda (float32 JAX, float64 numpy), all in this process:

(a) ``engine.simulate``: the full null-space impedance law with the default gains (inertia-aware
    damping, its matrices updated every 10 steps as ``ControllerConfig`` does by default),
    hold target, one random push per episode, metrics and envelope accumulation;
    batch = ``--batch``, chunk = ``--chunk-size`` (default: the batch), ``--steps`` control
    steps of 1 ms.
(b) raw physics: ``jit(vmap(lax.scan(mjx.step)))`` with gravity compensation only
    (τ = g(q) via ``qfrc_applied``, g from the previous step's position stage), same batch/steps.
    (a) and (b) are compiled (first call; compile = first call − median warm call), then timed
    in ``--repeats`` back-to-back pairs in one child process; a/b is the median of the pair
    ratios. If the child does not finish within ``--timeout`` seconds it is retried with (a)
    at ``--fallback-chunk`` and the table says so.
(c) the practitioner's loop (:mod:`nsi_jax.benchmarks.numpy_law`): the same law, same gains,
    numpy + MuJoCo C, one thread, ``--numpy-steps`` timed steps, extrapolated.
    (c') the same loop with unit-mass damping (no eigh per step: a cheaper law), for reference.

``--damping unit_mass`` runs (a) and (c) with unit-mass damping instead (same stiffness).

Prints env-steps/s, the ratios a/c (target ≥ 5) and a/b (target ≥ 0.9), then the peak resident
memory of ``nsi-jax simulate --episodes 4096 --duration 2`` run in a subprocess (no compilation
cache, so the compile is included; ``ru_maxrss`` of that child from ``os.wait4``), target
≤ 4 GB. Numbers drift on shared machines; compare the ratios of one run.
"""

from __future__ import annotations

import argparse
import dataclasses
import multiprocessing as mp
import os
import queue
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

import nsi_jax
from nsi_jax.benchmarks import numpy_law
from nsi_jax.plant._mjx import mjx
from nsi_jax.plant.dynamics import gravity_torque, make_state
from nsi_jax.simulation import engine
from nsi_jax.simulation.episodes import EpisodeSpec, TimingSpec
from nsi_jax.simulation.layout import EpisodeLayout


def closed_loop_fn(robot, gains, batch: int, chunk: int, steps: int) -> Callable[[], object]:
    """(a): one call of ``engine.simulate`` over ``batch`` episodes of ``steps`` steps."""
    spec = EpisodeSpec(timing=TimingSpec(duration_s=steps * 1e-3, control_dt_s=1e-3))
    key = jax.random.key(0)

    def run():
        return engine.simulate(robot, gains, spec, key, batch, chunk_size=chunk).metrics.diverged

    return run


def raw_physics_fn(robot, batch: int, steps: int) -> Callable[[], object]:
    """(b): ``jit(vmap(lax.scan(mjx.step)))`` with τ = g only (g from the position stage of the
    previous step), same batch and steps, the batch sharded over the devices as (a) shards
    its episodes."""
    m = robot.mjx_model

    def rollout(q):
        d = make_state(robot, q, jnp.zeros_like(q))

        def body(d, _):
            g = gravity_torque(robot, m, d)  # position stage of the previous step
            return mjx.step(m, d.replace(qfrc_applied=g)), None

        d, _ = jax.lax.scan(body, d, None, length=steps)
        return d.qpos

    f = jax.jit(jax.vmap(rollout))
    rng = np.random.default_rng(0)
    q = jnp.asarray(robot.q0 + 0.05 * rng.standard_normal((batch, robot.n)), robot.dtype)
    layout = EpisodeLayout.over_devices(batch)
    if layout.padded == batch:  # (a) pads its chunk; (b) shards only a batch that splits
        q = layout.put(q)
    return lambda: f(q)


def bench_gains(robot, damping: str) -> nsi_jax.Gains:
    """The default gains, with damping mode ``damping`` ("inertia" = the default) on both sides."""
    g = nsi_jax.Gains.default(robot)
    return dataclasses.replace(g, task_damping=damping, null_damping=damping)


def _seconds(fn) -> float:
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    return time.perf_counter() - t0


def paired_timing(fa, fb, repeats: int) -> dict:
    """Compile both, then time warm calls of ``fa`` and ``fb`` back to back ``repeats`` times.

    Returns first-call and median warm seconds of each and the median of the per-pair time
    ratios t_b / t_a (= rate a / rate b): on a shared machine the load drifts between calls,
    and a ratio of calls made seconds apart is steadier than a ratio of separate medians.
    """
    first_a, first_b = _seconds(fa), _seconds(fb)
    ta, tb = [], []
    for _ in range(repeats):
        ta.append(_seconds(fa))
        tb.append(_seconds(fb))
    return {
        "first_a": first_a,
        "first_b": first_b,
        "warm_a": statistics.median(ta),
        "warm_b": statistics.median(tb),
        "ratio_ab": statistics.median(y / x for x, y in zip(ta, tb, strict=True)),
    }


def _ab_child(batch, chunk, steps, repeats, damping, out) -> None:
    robot = nsi_jax.load_robot("panda")
    fa = closed_loop_fn(robot, bench_gains(robot, damping), batch, chunk, steps)
    out.put(paired_timing(fa, raw_physics_fn(robot, batch, steps), repeats))


def closed_loop_guarded(
    batch: int, chunk: int, steps: int, repeats: int, timeout: float, damping: str = "inertia"
) -> dict | None:
    """(a) and (b) timed in pairs (:func:`paired_timing`) in a spawned child; None if it did
    not finish within ``timeout``."""
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    proc = ctx.Process(
        target=_ab_child,
        args=(batch, chunk, steps, repeats, damping, out),
        daemon=True,
    )
    proc.start()
    try:
        return out.get(timeout=timeout)
    except queue.Empty:
        return None
    finally:
        if proc.is_alive():
            proc.kill()
        proc.join()


def numpy_loop(robot, gains, steps: int) -> float:
    """(c): closed-loop steps/s of the numpy + MuJoCo C law (20 N half-sine push on the flange
    body during the timed steps)."""
    seconds, d = numpy_law.run_closed_loop(
        robot, gains, steps, push_force_N=np.array([20.0, 0.0, 0.0]), push_onset=200
    )
    if not np.all(np.isfinite(d.qpos)):
        raise SystemExit("numpy loop diverged")
    return steps / seconds


def peak_memory(episodes: int, duration: float, chunk: int) -> tuple[float, float, int]:
    """(peak RSS [bytes], wall [s], return code) of ``nsi-jax simulate`` in a subprocess."""
    with tempfile.TemporaryDirectory(prefix="nsi_jax_bench_") as tmp:
        cmd = [
            sys.executable,
            "-m",
            "nsi_jax.cli",
            "simulate",
            "--robot",
            "panda",
            "--episodes",
            str(episodes),
            "--duration",
            str(duration),
            "--chunk-size",
            str(chunk),
            "--out",
            os.path.join(tmp, "out"),
            "--no-cache",
            "--no-progress",
        ]
        log = os.path.join(tmp, "log.txt")
        t0 = time.perf_counter()
        with open(log, "w") as f:
            proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT)
            _, status, usage = os.wait4(proc.pid, 0)  # this child's own peak RSS
        wall = time.perf_counter() - t0
        proc.returncode = rc = os.waitstatus_to_exitcode(status)
        if rc != 0:
            with open(log) as f:
                print(f.read()[-3000:], file=sys.stderr)
        # ru_maxrss: kilobytes on Linux, bytes on macOS
        scale = 1 if sys.platform == "darwin" else 1024
        return usage.ru_maxrss * scale, wall, rc


def main(argv=None) -> int:
    a = _parse(argv)
    robot = nsi_jax.load_robot("panda")
    gains = bench_gains(robot, a.damping)
    print(
        f"robot={robot.name} n={robot.n} dt={robot.dt * 1e3:g} ms, batch {a.batch} x {a.steps} "
        f"steps, float32, {a.damping} damping; jax {jax.__version__}, devices {jax.devices()}, "
        f"XLA flag in effect: {nsi_jax.flag_state()['in_effect']}",
        flush=True,
    )
    measured = _closed_loops(a)
    if measured is None:
        return 1
    res, chunk, note, hung = measured
    work = a.batch * a.steps
    rate_a, comp_a = work / res["warm_a"], res["first_a"] - res["warm_a"]
    rate_b, comp_b = work / res["warm_b"], res["first_b"] - res["warm_b"]
    note += f"chunk {chunk}"
    print(f"  (a) measured: {rate_a:,.0f} env-steps/s ({note})", flush=True)
    print(f"  (b) measured: {rate_b:,.0f} env-steps/s", flush=True)
    rate_c = numpy_loop(robot, gains, a.numpy_steps)
    rate_c2 = None
    if a.damping == "inertia":
        rate_c2 = numpy_loop(robot, bench_gains(robot, "unit_mass"), a.numpy_steps)

    rows = [
        (f"(a) nsi_jax closed loop, simulate, chunk {chunk}", rate_a, comp_a),
        ("(b) raw mjx.step, tau = g only", rate_b, comp_b),
        (f"(c) numpy + MuJoCo C, same law ({a.damping})", rate_c, None),
    ]
    if a.damping == "inertia":
        rows.append(("(c') numpy, unit-mass damping (cheaper)", rate_c2, None))
    print()
    print(f"{'engine':<44}{'env-steps/s':>13}{'s per batch':>13}{'compile [s]':>13}")
    for name, rate, comp in rows:
        c = "-" if comp is None else f"{comp:.1f}"
        print(f"{name:<44}{rate:>13,.0f}{work / rate:>13.1f}{c:>13}")
    ac, ab = rate_a / rate_c, res["ratio_ab"]
    ok = lambda x, t: "ok" if x >= t else "BELOW TARGET"  # noqa: E731
    print(f"a/c  = {ac:6.2f}  (target >= 5)    {ok(ac, 5.0)}")
    print(
        f"a/b  = {ab:6.2f}  (target >= 0.9)  {ok(ab, 0.9)}  (median of {a.repeats} back-to-back "
        "pairs)"
    )
    if a.damping == "inertia":
        print(f"a/c' = {rate_a / rate_c2:6.2f}  (numpy doing less work than (a))")
    print(f"(c) extrapolated: {work / rate_c:.0f} s for {a.batch} x {a.steps} steps")
    if hung:
        print(f"note (a): {note}")
    if not a.skip_memory:
        _memory(a)
    return 0


def _parse(argv) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="nsi-jax bench sim", description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=1024, help="episodes per call for (a) and (b)")
    p.add_argument("--steps", type=int, default=1000, help="control steps of 1 ms")
    p.add_argument("--chunk-size", type=int, default=None, help="chunk of (a) (default: batch)")
    p.add_argument("--timeout", type=float, default=900.0, help="limit for (a) [s]")
    p.add_argument("--fallback-chunk", type=int, default=256, help="chunk of (a) after a hang")
    p.add_argument("--numpy-steps", type=int, default=3000, help="timed steps of (c)")
    p.add_argument(
        "--damping",
        choices=("inertia", "unit_mass"),
        default="inertia",
        help="damping mode of the gains in (a) and (c) (default: inertia, the default gains)",
    )
    p.add_argument("--repeats", type=int, default=5, help="warm (a), (b) pairs timed (median)")
    p.add_argument("--memory-episodes", type=int, default=4096)
    p.add_argument("--memory-duration", type=float, default=2.0)
    p.add_argument("--memory-chunk-size", type=int, default=256)
    p.add_argument("--skip-memory", action="store_true")
    a = p.parse_args(argv)
    names = ("batch", "steps", "numpy_steps", "repeats", "memory_episodes", "fallback_chunk")
    for name in names:
        if getattr(a, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1")
    return a


def _closed_loops(a: argparse.Namespace):
    """(a) and (b) timed in a guarded subprocess: (results, chunk, note, whether the first
    chunk hung), retried once at ``--fallback-chunk`` after a hang; None if that hangs too."""
    chunk = a.batch if a.chunk_size is None else a.chunk_size
    res = closed_loop_guarded(a.batch, chunk, a.steps, a.repeats, a.timeout, a.damping)
    note, hung = "", res is None
    if hung:
        note = f"chunk {chunk} did not finish in {a.timeout:.0f} s (hang); "
        print(f"  (a) {note}retrying at chunk {a.fallback_chunk}", flush=True)
        chunk = a.fallback_chunk
        res = closed_loop_guarded(a.batch, chunk, a.steps, a.repeats, a.timeout, a.damping)
        if res is None:
            print(f"  (a) chunk {chunk} did not finish either; giving up", flush=True)
            return None
    return res, chunk, note, hung


def _memory(a: argparse.Namespace) -> None:
    """The peak memory of ``nsi-jax simulate`` on ``--memory-episodes`` episodes (subprocess)."""
    print(
        f"\nmemory: nsi-jax simulate --episodes {a.memory_episodes} --duration "
        f"{a.memory_duration:g} --chunk-size {a.memory_chunk_size} --no-cache (subprocess) ...",
        flush=True,
    )
    rss, wall, rc = peak_memory(a.memory_episodes, a.memory_duration, a.memory_chunk_size)
    status = "ok" if rss <= 4e9 and rc == 0 else "ABOVE TARGET" if rc == 0 else f"FAILED rc={rc}"
    print(
        f"peak RSS {rss / 1e9:.2f} GB ({rss / 2**20:,.0f} MiB), target <= 4 GB: {status}; "
        f"wall {wall:.0f} s "
        f"({a.memory_episodes * round(a.memory_duration * 1000) / wall:,.0f} env-steps/s "
        "incl. start-up and compile)"
    )


if __name__ == "__main__":
    raise SystemExit(main())
