"""Benchmark of the null-space bases and the dynamic projector built from each.

Run as ``python -m nsi_jax.benchmarks.nullspace [--batch 1024] [--runs 20] [--steps 50]``.

Random float32 problems (J (6, 7) Gaussian, M = A Aᵀ + 7 I, the same seeded data for every
variant), ``jax.jit(jax.vmap(...))``, ``block_until_ready``, two warm-up calls, then the
median of ``--runs`` calls, in µs per environment. Per basis variant: the basis Z alone, the
dynamic projector P₃ built from it, the reverse-mode gradient of Σ P₃² w.r.t. J (what gain
tuning through a rollout differentiates), and P₃ inside a ``--steps``-step ``lax.scan`` whose
carry J is updated from P every step (µs per environment-step), plus first-call (compile +
run) times of P₃ and of its gradient.

Many separate small LAPACK calls inside a large vmapped computation can hang the XLA CPU
runtime (seen in this project's measurements; here: the gradient of the separate
delete+det cofactors at batch 1024 sleeps forever in a futex). A hang cannot be interrupted
inside a process, so each variant is measured in its own child process (spawned one after
another, never two at once), and a measurement that does not finish within ``--timeout``
seconds is reported as hung and retried at ``--fallback-batch``.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import statistics
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

import nsi_jax  # noqa: F401  (sets the fast-CPU XLA flag before jax starts)
from nsi_jax.benchmarks import cofactors
from nsi_jax.law import nullspace as ns

BASES: dict[str, Callable[[jax.Array], jax.Array]] = {
    "cofactor/expansion": lambda J: cofactors.basis_cofactor(J, "expansion"),
    "cofactor/expansion_gather": lambda J: cofactors.basis_cofactor(J, "expansion_gather"),
    "cofactor/minors_det": lambda J: cofactors.basis_cofactor(J, "minors_det"),
    "cofactor/separate_det": lambda J: cofactors.basis_cofactor(J, "separate_det"),
    "cofactor/lu_adjugate": lambda J: cofactors.basis_cofactor(J, "lu_adjugate"),
    "partitioned (solve)": ns.basis_partitioned,
    "partitioned_scaled": ns.basis_partitioned_scaled,
    "orthonormal (QR)": lambda J: ns.basis_orthonormal(J, "qr"),
    "orthonormal (SVD)": lambda J: ns.basis_orthonormal(J, "svd"),
}


def problems(batch: int, n: int = 7, seed: int = 0) -> tuple[jax.Array, jax.Array]:
    """Random float32 J (batch, 6, n) and SPD M (batch, n, n)."""
    rng = np.random.default_rng(seed)
    J = rng.standard_normal((batch, 6, n)).astype(np.float32)
    A = rng.standard_normal((batch, n, n)).astype(np.float32)
    M = A @ np.swapaxes(A, 1, 2) + n * np.eye(n, dtype=np.float32)
    return jnp.asarray(J), jnp.asarray(M)


def time_call(f: Callable, *args, runs: int) -> tuple[float, float]:
    """(median wall time [s] of ``f(*args)`` after two warm-up calls, first-call time [s],
    i.e. compile + one run)."""
    t0 = time.perf_counter()
    jax.block_until_ready(f(*args))
    first = time.perf_counter() - t0
    for _ in range(2):
        jax.block_until_ready(f(*args))
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times), first


def projector_fn(name: str) -> Callable[[jax.Array, jax.Array], jax.Array]:
    if name == "khatib (reference)":
        return ns.projector_khatib
    basis = BASES[name]
    return lambda J, M: ns.projector_dynamic(basis(J), M)


def scan_fn(name: str, steps: int) -> Callable[[jax.Array, jax.Array], jax.Array]:
    """``steps`` dependent projector evaluations: J ← J + 1e-3·(P τ₀ row-broadcast)."""
    proj = projector_fn(name)
    tau0 = jnp.linspace(-1.0, 1.0, 7, dtype=jnp.float32)

    def rollout(J, M):
        def step(J, _):
            P = proj(J, M)
            J = J + 1e-3 * jnp.tanh(P @ tau0)[None, :]
            return J, P[0, 0]

        return jax.lax.scan(step, J, None, length=steps)[1]

    return rollout


QUANTITIES = ("Z", "P", "grad", "scan")


def measure(name: str, quantity: str, batch: int, runs: int, steps: int) -> tuple[float, float]:
    """(median [s], first call [s]) of one quantity of one variant at one batch size."""
    J, M = problems(batch)
    if quantity == "Z":
        return time_call(jax.jit(jax.vmap(BASES[name])), J, runs=runs)
    proj = projector_fn(name)
    if quantity == "P":
        return time_call(jax.jit(jax.vmap(proj)), J, M, runs=runs)
    if quantity == "grad":
        grad = jax.grad(lambda J, M: jnp.sum(proj(J, M) ** 2))
        return time_call(jax.jit(jax.vmap(grad)), J, M, runs=runs)
    if quantity == "scan":
        return time_call(jax.jit(jax.vmap(scan_fn(name, steps))), J, M, runs=max(runs // 4, 3))
    raise ValueError(quantity)


def _child(name: str, todo: list[tuple[str, int]], runs: int, steps: int, queue) -> None:
    for quantity, batch in todo:
        try:
            queue.put((quantity, batch, measure(name, quantity, batch, runs, steps)))
        except NotImplementedError:  # e.g. jax has no derivative of the full SVD
            queue.put((quantity, batch, None))


Result = tuple[str, int, "tuple[float, float] | str | None"]


def run_variant(
    name: str, batch: int, fallback: int, runs: int, steps: int, timeout: float
) -> list[Result]:
    """Measure every quantity of one variant in child processes, with hang detection.

    Returns (quantity, batch, (median [s], first call [s]) | "hung" | None) entries, None
    where the variant is not differentiable; a hung quantity is retried once at ``fallback``.
    """
    ctx = mp.get_context("spawn")
    todo = [(q, batch) for q in QUANTITIES if not (q == "Z" and name not in BASES)]
    results: list[Result] = []
    while todo:
        queue = ctx.Queue()
        proc = ctx.Process(target=_child, args=(name, todo, runs, steps, queue), daemon=True)
        proc.start()
        for quantity, b in list(todo):
            todo.remove((quantity, b))
            try:
                results.append(queue.get(timeout=timeout))
            except Exception:  # queue.Empty: the child hung (or crashed)
                results.append((quantity, b, "hung"))
                if b != fallback:
                    todo.insert(0, (quantity, fallback))
                break
        proc.kill()
        proc.join()
    return results


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--timeout", type=float, default=150.0, help="seconds per measurement")
    p.add_argument("--fallback-batch", type=int, default=64)
    args = p.parse_args(argv)

    B = args.batch
    print(
        f"jax {jax.__version__}, backend {jax.default_backend()}, batch {B}, float32, "
        f"median of {args.runs} runs (scan: {args.steps} steps, median of "
        f"{max(args.runs // 4, 3)})",
        flush=True,
    )
    table: dict[str, dict] = {}
    notes = []
    for name in [*BASES, "khatib (reference)"]:
        row: dict = {}
        for quantity, b, r in run_variant(
            name, B, args.fallback_batch, args.runs, args.steps, args.timeout
        ):
            if r == "hung":
                notes.append(
                    f"{name}: {quantity} did not finish in {args.timeout:.0f} s at batch {b} (hung)"
                )
                row.setdefault(quantity, "hung")
            elif r is None:
                row[quantity] = None
            else:
                per = b * (args.steps if quantity == "scan" else 1)
                row[quantity] = (r[0] / per * 1e6, r[1], b)
        table[name] = row
        print(f"  measured {name}", flush=True)
    print_table(table, B)
    for note in notes:
        print("  note:", note)


def print_table(table: dict[str, dict], B: int) -> None:
    ref = table["cofactor/expansion"]

    def cell(row: dict, q: str) -> str:
        v = row.get(q, "—")
        if v is None or v == "—":
            return f"{'—':>15}"
        if v == "hung":
            return f"{'hung':>15}"
        t, _, b = v
        r = ref.get(q)
        ratio = f"{t / r[0]:5.2f}x" if isinstance(r, tuple) and r[2] == b else ""
        value = f"{t:.3f}" + ("" if b == B else f"@{b}")
        return f"{value:>8} {ratio:>6}"

    def first(row: dict, q: str) -> str:
        v = row.get(q)
        return f"{v[1]:10.2f}" if isinstance(v, tuple) else f"{'—':>10}"

    print()
    print(
        f"µs per environment at batch {B} (ratio to cofactor/expansion); scan: µs per "
        "environment-step; first: seconds for the first call (compile + run); "
        "@b: measured at batch b"
    )
    print(
        f"{'basis':26s} {'Z':>15} {'P_dyn from Z':>15} {'grad P_dyn':>15} {'P_dyn in scan':>15}"
        f" {'first P':>10} {'first grad':>10}"
    )
    for name, row in table.items():
        print(
            f"{name:26s} {cell(row, 'Z')} {cell(row, 'P')} {cell(row, 'grad')} "
            f"{cell(row, 'scan')} {first(row, 'P')} {first(row, 'grad')}"
        )


if __name__ == "__main__":
    main()
