"""Benchmark: gradient tuning against CMA-ES, random search and finite-difference descent.

``nsi-jax bench tune [--robot panda] [--param diagonal,full] [--budget-s 240] [--batch 32]
[--heldout 64] [--duration S] [--seed 0] [--methods gradient,cma,random,fd] [--out DIR]
[--quick]``

One process, one problem per parameterization (:func:`tuning.objective.make_problem` on the
default tuning scenario), the same start θ (``param.init_theta(Gains.default(robot))``), the
same minibatch stream (step k draws ``fold_in(key(seed), k)`` through the episode sampler, as
:class:`tuning.tuner.Tuner` does) and the same held-out set and evaluator
(:meth:`Tuner.evaluate`, ``heldout`` episodes of seed ``seed + 1_000_003``) for every method:

* ``gradient``: our tuner's reverse-mode program (``Tuner.gradient``) and its Adam
  (:func:`tuning.tuner.optimizer`: warm-up + cosine over the number of steps the budget allows,
  estimated from the first warm step); incumbent: the current iterate.
* ``cma``: CMA-ES (the ``cma`` package, default population, σ₀ = ``--sigma0`` θ units, start
  θ₀) on the flat vector of free parameters; each generation shares one fresh minibatch (common
  random numbers, so the ranking inside a generation is not noise); incumbent: the
  distribution mean (``es.result.xfavorite``, pycma's recommendation for noisy functions).
  Skipped with a note if ``cma`` is not installed (``pip install 'nsi-jax[bench]'``).
* ``random``: rounds of λ (CMA-ES's default population size) normal samples θ₀ + σ₀ z; each
  round's fresh minibatch also re-evaluates the incumbent, which a sample replaces only by
  beating it on the same episodes (keeping the best of fresh, different minibatches would keep
  the luckiest minibatch, not the best θ); incumbent: the best so far.
* ``fd``: central differences on the flat vector (2 d forward evaluations per step, all on the
  step's minibatch, step ``--fd-step`` θ units) into the same Adam; incumbent: the iterate.

The black-box methods evaluate ``program_jit(tuning.objective.loss_fn(problem))`` (the forward
program, through the serialized-program cache like the tuner's gradient). Each method builds its
own programs inside its timed region, so its wall time includes its compile (or cache load),
which is also reported on its own. By default each program is first compiled once, untimed
(the "prewarm", reported: a cold compile when the caches were empty), so that every method's
in-run compile is a load from the caches, as on a user's second run; the verdict also gives the
ratio with both sides' cold compile added instead. ``--no-prewarm`` leaves each cold compile to
the first method that needs the program. The held-out evaluations (every ``--eval-every-s`` seconds
of method time, and at the end) are not timed. A method stops at the first iteration boundary
past its budget (it runs at least one iteration). Episodes simulated count every episode a
method ran (a gradient episode costs several forward episodes; the wall-time axis shows that).

Prints a table (final held-out loss, wall time to reach CMA-ES's final held-out loss,
interpolated between checkpoints, and its ratio to CMA-ES's wall time, episodes, compile) and
the targets (≤ 1/5 of CMA-ES's wall with ``full``, ≤ 1/2 with ``diagonal``); writes
``bench_tune.json`` (every trace, settings, load averages, versions) and ``bench_tune.png``
(held-out loss against wall time and against episodes) to ``--out``. Timings from a shared
machine drift; the load averages before and after each method are recorded.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from nsi_jax.errors import ConfigError

METHODS = ("gradient", "cma", "random", "fd")
KINDS = ("diagonal", "full")
TARGET_RATIO = {"full": 0.2, "diagonal": 0.5}
LABELS = {
    "gradient": "gradient (ours)",
    "cma": "CMA-ES",
    "random": "random search",
    "fd": "finite-difference GD",
}
QUICK = {"budget_s": 6.0, "batch": 4, "heldout": 8, "duration": 0.05, "param": "diagonal"}
CMA_MISSING = (
    "bench tune: note: CMA-ES skipped: the 'cma' package is not installed "
    "(pip install 'nsi-jax[bench]' or pip install cma); no ratios against CMA-ES"
)
JSON_NAME = "bench_tune.json"
PNG_NAME = "bench_tune.png"


# -- arguments -----------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="nsi-jax bench tune",
        description="Gradient tuning vs CMA-ES, random search and finite-difference gradient "
        "descent: held-out loss against wall time and episodes, same problem for every method.",
    )
    p.add_argument("--robot", default="panda", help="built-in name or model path (panda)")
    p.add_argument("--param", default="diagonal,full", help="comma-separated: diagonal,full")
    p.add_argument(
        "--methods",
        default=",".join(METHODS),
        help=f"comma-separated subset of {','.join(METHODS)}",
    )
    p.add_argument(
        "--budget-s",
        type=float,
        default=240.0,
        help="wall-clock budget per method and parameterization, compile included (240)",
    )
    p.add_argument(
        "--eval-every-s",
        type=float,
        default=None,
        help="method time between held-out evaluations (budget / 12)",
    )
    p.add_argument(
        "--batch", type=int, default=None, help="episodes per minibatch (the tuner's default)"
    )
    p.add_argument(
        "--heldout", type=int, default=None, help="held-out episodes (the tuner's default)"
    )
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        help="episode horizon [s] (the tuning scenario's, 1 s)",
    )
    p.add_argument("--seed", type=int, default=0, help="minibatch seed (0; held-out: +1000003)")
    p.add_argument(
        "--lr", type=float, default=None, help="Adam peak step, θ units (the tuner's default)"
    )
    p.add_argument(
        "--sigma0", type=float, default=1.0, help="CMA-ES σ₀ and random-search spread, θ units (1)"
    )
    p.add_argument(
        "--fd-step", type=float, default=0.02, help="central-difference step, θ units (0.02)"
    )
    p.add_argument("--out", default="runs/bench_tune", help="folder for the JSON and the plot")
    p.add_argument("--no-cache", action="store_true", help="no compile caches")
    p.add_argument(
        "--no-prewarm",
        action="store_true",
        help="do not compile the forward and gradient programs before the timed runs (the "
        "first method to use a program then pays its cold compile)",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="tiny smoke run (budget 6 s, batch 4, held-out 8, 0.05 s episodes, "
        "diagonal) unless those options are given",
    )
    return p


def _csv(text: str, allowed: Sequence[str], field: str) -> tuple[str, ...]:
    items = tuple(x.strip() for x in text.split(",") if x.strip())
    if not items:
        raise ConfigError(f"{field}: give at least one of {','.join(allowed)}")
    unknown = [x for x in items if x not in allowed]
    if unknown:
        raise ConfigError(f"{field}: unknown {unknown}; choose from {','.join(allowed)}")
    return tuple(dict.fromkeys(items))


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    """Parse and check the options (ConfigError naming the option); applies ``--quick``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    if args.quick:
        given = {a.split("=")[0] for a in argv if a.startswith("--")}
        for name, value in QUICK.items():
            if f"--{name.replace('_', '-')}" not in given:
                setattr(args, name, value)
    from ..tuner import TuneSettings  # imports jax, creates no array

    defaults = TuneSettings()
    if args.batch is None:
        args.batch = defaults.batch
    if args.heldout is None:
        args.heldout = defaults.heldout
    if args.lr is None:
        args.lr = defaults.learning_rate
    args.kinds = _csv(args.param, KINDS, "--param")
    args.method_list = _csv(args.methods, METHODS, "--methods")
    for name in ("batch", "heldout"):
        v = getattr(args, name)
        if v < 1:
            raise ConfigError(f"--{name}: must be >= 1, got {v}")
    for name in ("budget_s", "lr", "sigma0", "fd_step"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v > 0):
            raise ConfigError(f"--{name.replace('_', '-')}: must be > 0, got {v}")
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise ConfigError(f"--duration: must be > 0 seconds, got {args.duration}")
    if args.eval_every_s is None:
        args.eval_every_s = args.budget_s / 12.0
    elif not (math.isfinite(args.eval_every_s) and args.eval_every_s > 0):
        raise ConfigError(f"--eval-every-s: must be > 0, got {args.eval_every_s}")
    return args


# -- traces and the table (pure; tested on fake traces) --------------------------------------


def time_to_reach(
    times: Sequence[float], losses: Sequence[float], target: float, interpolate: bool = True
) -> float | None:
    """First time the loss trace is ≤ ``target``: linear between the checkpoint before and the
    first checkpoint at or below it (``interpolate``), else that checkpoint's time; None if
    never. Non-finite losses never count as reached."""
    if len(times) != len(losses):
        raise ValueError(f"times ({len(times)}) and losses ({len(losses)}) differ in length")
    for i, (t, loss) in enumerate(zip(times, losses, strict=True)):
        if math.isfinite(loss) and loss <= target:
            if not interpolate or i == 0:
                return float(t)
            t0, l0 = times[i - 1], losses[i - 1]
            if not math.isfinite(l0) or l0 <= loss:
                return float(t)
            frac = (l0 - target) / (l0 - loss)
            return float(t0 + frac * (t - t0))
    return None


@dataclasses.dataclass
class Trace:
    """One method on one parameterization: held-out checkpoints and costs."""

    method: str
    kind: str
    wall_s: list[float] = dataclasses.field(default_factory=list)
    episodes: list[int] = dataclasses.field(default_factory=list)
    heldout: list[float] = dataclasses.field(default_factory=list)
    minibatch: list[float | None] = dataclasses.field(default_factory=list)
    iterations: int = 0
    compile_s: float | None = None
    program_source: str | None = None
    load_before: tuple[float, ...] = ()
    load_after: tuple[float, ...] = ()
    eval_s: float = 0.0
    notes: list[str] = dataclasses.field(default_factory=list)

    def add(self, wall: float, episodes: int, heldout: float, minibatch: float | None) -> None:
        self.wall_s.append(float(wall))
        self.episodes.append(int(episodes))
        self.heldout.append(float(heldout))
        self.minibatch.append(None if minibatch is None else float(minibatch))

    @property
    def final(self) -> float:
        return self.heldout[-1] if self.heldout else math.nan

    @property
    def total_wall(self) -> float:
        return self.wall_s[-1] if self.wall_s else math.nan

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def summarize(traces: Sequence[Trace]) -> list[dict[str, Any]]:
    """One row per trace: final held-out loss, time (interpolated; and at the checkpoint) to
    reach CMA-ES's final held-out loss of the same parameterization, its ratio to CMA-ES's wall
    time, episodes, compile."""
    cma = {t.kind: t for t in traces if t.method == "cma" and t.heldout}
    rows = []
    for t in traces:
        ref = cma.get(t.kind)
        row: dict[str, Any] = {
            "method": t.method,
            "param": t.kind,
            "start_loss": t.heldout[0] if t.heldout else math.nan,
            "final_loss": t.final,
            "wall_s": t.total_wall,
            "episodes": t.episodes[-1] if t.episodes else 0,
            "iterations": t.iterations,
            "compile_s": t.compile_s,
            "program_source": t.program_source,
            "cma_final_loss": None,
            "t_reach_s": None,
            "t_reach_checkpoint_s": None,
            "ratio_vs_cma_wall": None,
        }
        if ref is not None:
            target = ref.final
            row["cma_final_loss"] = target
            row["t_reach_s"] = time_to_reach(t.wall_s, t.heldout, target)
            row["t_reach_checkpoint_s"] = time_to_reach(t.wall_s, t.heldout, target, False)
            if row["t_reach_s"] is not None and ref.total_wall > 0:
                row["ratio_vs_cma_wall"] = row["t_reach_s"] / ref.total_wall
        rows.append(row)
    return rows


def _fmt(x: Any, spec: str = ".4g", none: str = "—") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return none
    return format(x, spec)


def format_table(rows: Sequence[dict[str, Any]]) -> str:
    head = (
        "method",
        "param",
        "held-out start→final",
        "t→CMA final [s]",
        "÷ CMA wall",
        "wall [s]",
        "episodes",
        "iters",
        "compile [s]",
    )
    body = []
    for r in rows:
        ratio = r["ratio_vs_cma_wall"]
        reach = r["t_reach_s"]
        if r["cma_final_loss"] is None:
            reach_txt = ratio_txt = "n/a"
        else:
            reach_txt = _fmt(reach, ".1f", "never")
            ratio_txt = _fmt(ratio, ".3f", "never")
        src = r["program_source"]
        comp = _fmt(r["compile_s"], ".1f") + (f" ({src})" if src else "")
        body.append(
            (
                LABELS.get(r["method"], r["method"]),
                r["param"],
                f"{_fmt(r['start_loss'])} → {_fmt(r['final_loss'])}",
                reach_txt,
                ratio_txt,
                _fmt(r["wall_s"], ".1f"),
                str(r["episodes"]),
                str(r["iterations"]),
                comp,
            )
        )
    widths = [
        max(len(h), *(len(b[i]) for b in body)) if body else len(h) for i, h in enumerate(head)
    ]
    line = lambda cells: "  ".join(c.ljust(w) for c, w in zip(cells, widths, strict=True))  # noqa: E731
    out = [line(head), line(tuple("-" * w for w in widths))]
    out += [line(b) for b in body]
    return "\n".join(out)


def verdicts(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The targets: gradient reaches CMA-ES's final held-out loss within TARGET_RATIO of
    CMA-ES's wall time (per parameterization that has both)."""
    out = []
    for r in rows:
        if r["method"] != "gradient" or r["cma_final_loss"] is None:
            continue
        target = TARGET_RATIO[r["param"]]
        ratio = r["ratio_vs_cma_wall"]
        v = {
            "param": r["param"],
            "target_ratio": target,
            "ratio": ratio,
            "met": ratio is not None and ratio <= target,
            "cma_final_loss": r["cma_final_loss"],
            "gradient_final_loss": r["final_loss"],
        }
        if ratio is None:
            v["text"] = (
                f"{r['param']}: MISSED: the gradient tuner never reached CMA-ES's final held-out "
                f"loss {r['cma_final_loss']:.4g} (its final: {r['final_loss']:.4g}, "
                f"{r['final_loss'] / r['cma_final_loss']:.2f}× CMA-ES's)"
            )
        else:
            verdict = "met" if v["met"] else f"MISSED by {ratio / target:.2f}×"
            v["text"] = (
                f"{r['param']}: {verdict}: reached CMA-ES's final held-out loss "
                f"{r['cma_final_loss']:.4g} at {r['t_reach_s']:.1f} s = {ratio:.3f} of CMA-ES's "
                f"wall time (target ≤ {target:g}; at the checkpoint: "
                f"{_fmt(r['t_reach_checkpoint_s'], '.1f')} s)"
            )
        out.append(v)
    return out


def cold_start_ratio(
    rows: Sequence[dict[str, Any]], prewarm: dict[str, Any] | None, kind: str
) -> float | None:
    """The gradient/CMA-ES time ratio had neither program been cached: each side's in-run
    compile (a cache load after the prewarm) replaced by the cold compile measured in the
    prewarm. None without a prewarm that compiled both programs cold, or without a crossing."""
    if not prewarm or prewarm.get("gradient_source") != "exported":
        return None
    if prewarm.get("forward_source") != "exported":
        return None
    by = {r["method"]: r for r in rows if r["param"] == kind}
    g, c = by.get("gradient"), by.get("cma")
    if g is None or c is None or g["t_reach_s"] is None:
        return None
    extra_g = prewarm["gradient_s"] - (g["compile_s"] or 0.0)
    extra_c = prewarm["forward_s"] - (c["compile_s"] or 0.0)
    return (g["t_reach_s"] + extra_g) / (c["wall_s"] + extra_c)


def _prewarm_text(pw: dict[str, Any]) -> str:
    parts = [f"forward {pw['forward_s']:.1f} s ({pw['forward_source']})"]
    if "gradient_s" in pw:
        parts.append(f"gradient {pw['gradient_s']:.1f} s ({pw['gradient_source']})")
    return ", ".join(parts) + " for the first call, compile (or cache load) included"


def load_cma():
    """The ``cma`` module, or None (after printing :data:`CMA_MISSING`)."""
    try:
        import cma
    except ImportError:
        print(CMA_MISSING, file=sys.stderr, flush=True)
        return None
    return cma


# -- running the methods ---------------------------------------------------------------------


class Clock:
    """Method time: runs between ``start`` and ``stop`` (held-out evaluations are outside)."""

    def __init__(self) -> None:
        self.elapsed = 0.0
        self._t0: float | None = None

    def start(self) -> None:
        self._t0 = time.perf_counter()

    def stop(self) -> None:
        if self._t0 is not None:
            self.elapsed += time.perf_counter() - self._t0
            self._t0 = None

    @property
    def now(self) -> float:
        extra = 0.0 if self._t0 is None else time.perf_counter() - self._t0
        return self.elapsed + extra


@dataclasses.dataclass
class Context:
    """What every method shares on one parameterization."""

    problem: Any
    settings: Any  # TuneSettings (batch, seed, lr)
    theta0: Any
    evaluate: Callable[[Any], float]  # held-out loss (untimed)
    start_loss: float
    budget_s: float
    eval_every_s: float
    sigma0: float
    fd_step: float
    program_dir: Any


class Run:
    """One method's clock, episode count and checkpoints."""

    def __init__(self, ctx: Context, trace: Trace):
        self.ctx, self.trace = ctx, trace
        self.clock = Clock()
        self.episodes = 0
        self.next_eval = ctx.eval_every_s
        trace.load_before = os.getloadavg()
        trace.add(0.0, 0, ctx.start_loss, None)
        self.clock.start()

    def done(self) -> bool:
        return self.clock.now >= self.ctx.budget_s

    def checkpoint(self, theta, minibatch: float | None, force: bool = False) -> None:
        """Evaluate the incumbent on the held-out set if one is due (clock stopped)."""
        if not force and self.clock.now < self.next_eval:
            return
        self.clock.stop()
        t0 = time.perf_counter()
        loss = self.ctx.evaluate(theta)
        self.trace.eval_s += time.perf_counter() - t0
        self.trace.add(self.clock.elapsed, self.episodes, loss, minibatch)
        while self.next_eval <= self.clock.elapsed:
            self.next_eval += self.ctx.eval_every_s
        self.clock.start()

    def finish(self, theta, minibatch: float | None) -> Trace:
        self.clock.stop()
        if not self.trace.wall_s or self.trace.wall_s[-1] < self.clock.elapsed:
            self.checkpoint(theta, minibatch, force=True)
            self.clock.stop()
        self.trace.load_after = os.getloadavg()
        return self.trace


def _first_and_warm(first: float, warm: Sequence[float]) -> float:
    return max(0.0, first - statistics.median(warm)) if warm else first


def forward_program(ctx: Context):
    """The forward minibatch loss ``(θ, episodes, valid) -> (loss, terms)``, jitted, through
    the serialized-program cache (a fresh object: its load/compile is the caller's cost)."""
    from nsi_jax.runtime.jit import program_jit
    from nsi_jax.runtime.program_cache import CachedProgram

    from ..objective import loss_fn

    p = ctx.problem
    return CachedProgram(
        program_jit(loss_fn(p)),
        f"loss-{p.robot.name}",
        dict(p.key_parts(), program="forward-loss"),
        ctx.program_dir,
    )


def prewarm(ctx: Context, evaluator, gradient: bool) -> dict[str, Any]:
    """Compile (or load) the forward and gradient programs once, untimed, so that every
    method's in-run compile is a load from the caches; returns the first-call times and
    whether each program was compiled ("exported") or loaded."""
    import jax

    eps = evaluator.minibatch(0)
    fwd = forward_program(ctx)
    t0 = time.perf_counter()
    jax.block_until_ready(fwd(ctx.theta0, eps, evaluator.layout.valid()))
    out: dict[str, Any] = {
        "forward_s": time.perf_counter() - t0,
        "forward_source": fwd.last_source,
    }
    if gradient:
        t0 = time.perf_counter()
        jax.block_until_ready(evaluator.gradient(ctx.theta0, 0).loss)
        out["gradient_s"] = time.perf_counter() - t0
        out["gradient_source"] = evaluator.grad_program.last_source
    return out


class BlackBox:
    """Forward evaluations of flat parameter vectors on the shared minibatch stream."""

    def __init__(self, ctx: Context, run: Run):
        import jax
        import jax.numpy as jnp

        from nsi_jax.simulation import engine
        from nsi_jax.simulation.layout import EpisodeLayout

        from ..tuner import place

        self.place = place
        self.ctx, self.run = ctx, run
        self.jax, self.jnp = jax, jnp
        p = ctx.problem
        self.param = p.param
        self.program = forward_program(ctx)
        self.sample = engine.sample_program(p.robot, p.spec, ctx.program_dir)
        self.key = jax.random.key(ctx.settings.seed)
        # the same layout as the gradient tuner's: episodes sharded over every device
        self.layout = EpisodeLayout.over_devices(ctx.settings.batch)
        self.valid = self.layout.valid()
        self.x0 = jax.device_get(self.param.flatten(ctx.theta0)).astype("float64")
        self.dtype = self.param.flatten(ctx.theta0).dtype
        self.calls = 0
        self.first_s: float | None = None
        self.warm_s: list[float] = []

    def minibatch(self, step: int):
        return self.layout.sample(self.sample, self.jax.random.fold_in(self.key, step))

    def theta(self, x):
        # placed like θ₀ (see main): one compiled variant per program
        vec = self.place(self.jnp.asarray(x, self.dtype))
        return self.param.unflatten(vec, self.ctx.theta0)

    def loss(self, x, episodes) -> float:
        t0 = time.perf_counter()
        value, _ = self.program(self.theta(x), episodes, self.valid)
        value = float(value)
        dt = time.perf_counter() - t0
        if self.first_s is None:
            self.first_s = dt
        elif len(self.warm_s) < 20:
            self.warm_s.append(dt)
        self.calls += 1
        self.run.episodes += self.ctx.settings.batch
        return value if math.isfinite(value) else math.inf

    def record_compile(self, trace: Trace) -> None:
        if self.first_s is not None:
            trace.compile_s = _first_and_warm(self.first_s, self.warm_s)
        trace.program_source = self.program.last_source


def run_gradient(ctx: Context, trace: Trace) -> Trace:
    import jax
    import numpy as np

    from nsi_jax.runtime.program_cache import CachedProgram

    from .. import adam as adam_lib
    from ..tuner import Tuner, optimizer

    run = Run(ctx, trace)
    s = ctx.settings
    tuner = Tuner(ctx.problem, s, program_dir=ctx.program_dir)
    # a program of its own, loaded in the timed region as every method's is: Tuner would share
    # the one the prewarm's tuner (still alive) loaded
    g = tuner.grad_program
    tuner.grad_program = CachedProgram(g.fn, g.name, g.key_parts, g.directory)

    def make_update(steps: int):
        opt = optimizer(dataclasses.replace(s, steps=max(2, steps)))

        def update(theta, state, grad):
            updates, state = opt.update(grad, state, theta)
            return adam_lib.apply_updates(theta, updates), state

        return opt, jax.jit(update)

    opt, update = make_update(2)  # lr(0) is the same for every length; fixed after step 1
    theta, state = ctx.theta0, opt.init(ctx.theta0)
    first, warm, loss = None, [], None
    k = 0
    while True:
        t0 = time.perf_counter()
        out = tuner.gradient(theta, k)
        loss = float(out.loss)
        finite = np.isfinite(loss) and all(
            bool(np.all(np.isfinite(np.asarray(g)))) for g in jax.tree.leaves(out.grad)
        )
        dt = time.perf_counter() - t0
        if first is None:
            first = dt
        else:
            warm.append(dt)
        if k == 1:  # the length of the schedule from the first warm step
            steps = k + 1 + max(1, int((ctx.budget_s - run.clock.now) / dt))
            opt, update = make_update(steps)
            trace.notes.append(f"Adam schedule over {max(2, steps)} steps (from the step time)")
        if finite:
            theta, state = update(theta, state, out.grad)
        else:
            trace.notes.append(f"step {k}: non-finite gradient, update skipped")
        run.episodes += s.batch
        k += 1
        trace.iterations = k
        if run.done():
            break
        run.checkpoint(theta, loss)
    trace.compile_s = _first_and_warm(first, warm)
    trace.program_source = tuner.grad_program.last_source
    return run.finish(theta, loss)


def run_cma(ctx: Context, trace: Trace, cma) -> Trace:
    run = Run(ctx, trace)
    bb = BlackBox(ctx, run)
    es = cma.CMAEvolutionStrategy(bb.x0, ctx.sigma0, {"seed": ctx.settings.seed + 1, "verbose": -9})
    trace.notes.append(f"population {es.popsize}, dimension {bb.x0.size}")
    best = None
    g = 0
    while True:
        xs = es.ask()
        eps = bb.minibatch(g)
        fs = [bb.loss(x, eps) for x in xs]
        finite = [f for f in fs if math.isfinite(f)]
        penalty = 10.0 * max(finite) if finite else 1e10
        es.tell(xs, [f if math.isfinite(f) else penalty for f in fs])
        best = min(finite) if finite else None
        g += 1
        trace.iterations = g
        if run.done():
            break
        run.checkpoint(bb.theta(es.result.xfavorite), best)
    bb.record_compile(trace)
    return run.finish(bb.theta(es.result.xfavorite), best)


def popsize(d: int) -> int:
    """CMA-ES's default population size ``4 + ⌊3 ln d⌋``."""
    return 4 + int(3 * math.log(d))


def run_random(ctx: Context, trace: Trace) -> Trace:
    import numpy as np

    run = Run(ctx, trace)
    bb = BlackBox(ctx, run)
    rng = np.random.default_rng(ctx.settings.seed + 2)
    lam = popsize(bb.x0.size)
    trace.notes.append(f"{lam} samples per round + the incumbent on the round's minibatch")
    best_x, best_f = bb.x0, math.inf
    r = 0
    while True:
        eps = bb.minibatch(r)
        best_f = bb.loss(best_x, eps)  # the incumbent on this round's episodes
        for _ in range(lam):
            x = bb.x0 + ctx.sigma0 * rng.standard_normal(bb.x0.size)
            f = bb.loss(x, eps)
            if f < best_f:
                best_x, best_f = x, f
        r += 1
        trace.iterations = r
        if run.done():
            break
        run.checkpoint(bb.theta(best_x), best_f)
    bb.record_compile(trace)
    return run.finish(bb.theta(best_x), best_f)


def run_fd(ctx: Context, trace: Trace) -> Trace:
    import jax
    import numpy as np

    from .. import adam as adam_lib
    from ..tuner import optimizer

    run = Run(ctx, trace)
    bb = BlackBox(ctx, run)
    s, h = ctx.settings, ctx.fd_step
    d = bb.x0.size
    opt, update, x, state = None, None, np.array(bb.x0), None
    loss = None
    k = 0
    while True:
        t0 = time.perf_counter()
        eps = bb.minibatch(k)
        grad = np.zeros(d)
        fsum = 0.0
        for i in range(d):
            e = np.zeros(d)
            e[i] = h
            fp, fm = bb.loss(x + e, eps), bb.loss(x - e, eps)
            grad[i] = (fp - fm) / (2 * h)
            fsum += fp + fm
        loss = fsum / (2 * d)
        if opt is None:  # schedule length from this step's warm calls
            step_s = 2 * d * statistics.median(bb.warm_s) if bb.warm_s else time.perf_counter() - t0
            steps = 1 + max(1, int((ctx.budget_s - run.clock.now) / step_s))
            opt = optimizer(dataclasses.replace(s, steps=max(2, steps)))
            trace.notes.append(f"Adam schedule over {max(2, steps)} steps (from the step time)")

            def _update(v, st, g, opt=opt):
                updates, st = opt.update(g, st, v)
                return adam_lib.apply_updates(v, updates), st

            update = jax.jit(_update)
            state = opt.init(jax.numpy.asarray(x, bb.dtype))
        if np.all(np.isfinite(grad)):
            xj, state = update(
                jax.numpy.asarray(x, bb.dtype), state, jax.numpy.asarray(grad, bb.dtype)
            )
            x = np.asarray(xj, np.float64)
        else:
            trace.notes.append(f"step {k}: non-finite difference, update skipped")
        k += 1
        trace.iterations = k
        if run.done():
            break
        run.checkpoint(bb.theta(x), loss)
    bb.record_compile(trace)
    return run.finish(bb.theta(x), loss)


# -- output ----------------------------------------------------------------------------------


def figure(traces: Sequence[Trace], kinds: Sequence[str]):
    from nsi_jax.files.report import blank_figure

    fig = blank_figure(3.4 * len(kinds))
    axes = fig.subplots(len(kinds), 2, squeeze=False)
    colors = {"gradient": "C0", "cma": "C1", "random": "C2", "fd": "C3"}
    for row, kind in enumerate(kinds):
        ax_t, ax_e = axes[row]
        for t in traces:
            if t.kind != kind:
                continue
            kw = {"color": colors.get(t.method), "marker": ".", "label": LABELS[t.method]}
            ax_t.plot(t.wall_s, t.heldout, **kw)
            ax_e.plot([max(e, 1) for e in t.episodes], t.heldout, **kw)
            if t.method == "cma":
                for ax in (ax_t, ax_e):
                    ax.axhline(t.final, color=colors["cma"], ls=":", lw=0.8)
        for ax in (ax_t, ax_e):
            ax.set_yscale("log")
            ax.set_ylabel(f"held-out loss ({kind})")
            ax.grid(True, which="both", alpha=0.3)
        ax_e.set_xscale("log")
        ax_t.set_xlabel("wall time, compile incl., held-out eval. excl. [s]")
        ax_e.set_xlabel("episodes simulated (0 drawn at 1)")
        ax_t.legend(fontsize=8)
    return fig


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    t_process = time.perf_counter()
    import dataclasses as dc

    import nsi_jax
    from nsi_jax.runtime import cache
    from nsi_jax.simulation.episodes import push_body_ids

    root = cache.enable() if not args.no_cache else None
    from .. import objective as obj
    from ..tuner import TuneSettings

    cma = load_cma() if "cma" in args.method_list else None
    robot = nsi_jax.load_robot(args.robot)
    spec = obj.DEFAULT_SPEC
    if args.duration is not None:
        spec = spec.replace(timing=dc.replace(spec.timing, duration_s=args.duration))
    push_body_ids(robot, spec)
    settings = TuneSettings(
        batch=args.batch, heldout=args.heldout, seed=args.seed, learning_rate=args.lr
    )
    out = Path(args.out).expanduser()
    out.mkdir(parents=True, exist_ok=True)
    load0 = os.getloadavg()
    print(
        f"nsi-jax bench tune: robot={robot.name} param={','.join(args.kinds)} "
        f"methods={','.join(args.method_list)} budget={args.budget_s:g} s/method "
        f"batch={args.batch} heldout={args.heldout} horizon={spec.timing.duration_s:g} s "
        f"seed={args.seed} cpus={os.cpu_count()} load={' '.join(f'{x:.2f}' for x in load0)} "
        f"cache={root or 'off'}",
        flush=True,
    )
    traces: list[Trace] = []
    setup: dict[str, Any] = {}
    for kind in args.kinds:
        setup[kind] = _run_kind(args, kind, robot, spec, settings, cma, traces)
    doc = _report(args, traces, setup, load0, t_process)
    _write(out, args, doc, traces, robot, spec, cma, t_process)
    return 0


def _run_kind(args, kind: str, robot, spec, settings, cma, traces: list[Trace]) -> dict:
    """Every method of ``args`` on one parameterization (traces appended to ``traces``);
    returns its setup figures (free parameters, start loss, first evaluation, prewarm)."""
    import nsi_jax
    from nsi_jax.runtime import cache

    from .. import objective as obj
    from ..params import Parameterization
    from ..tuner import Tuner, place

    program_dir = cache.program_dir()
    param = Parameterization.for_robot(robot, kind=kind)
    problem = obj.make_problem(robot, param, spec)
    # θ₀ placed like a jitted update's output (tuner.place): a program called first with
    # uncommitted and then with committed inputs is compiled twice (the sharding is part
    # of the lowered program, hence of the XLA cache key)
    theta0 = place(param.init_theta(nsi_jax.Gains.default(robot)))
    evaluator = Tuner(problem, settings, program_dir=program_dir)
    t0 = time.perf_counter()
    start_loss, _ = evaluator.evaluate(theta0)  # compiles the held-out program (untimed)
    setup = {
        "free_params": param.num_params(),
        "start_loss": start_loss,
        "first_heldout_eval_s": time.perf_counter() - t0,
    }
    print(
        f"[{kind}] {param.num_params()} free parameters; held-out loss of the start "
        f"gains {start_loss:.4g} ({setup['first_heldout_eval_s']:.1f} s)",
        flush=True,
    )
    ctx = Context(
        problem=problem,
        settings=settings,
        theta0=theta0,
        evaluate=lambda th, ev=evaluator: ev.evaluate(th)[0],
        start_loss=start_loss,
        budget_s=args.budget_s,
        eval_every_s=args.eval_every_s,
        sigma0=args.sigma0,
        fd_step=args.fd_step,
        program_dir=program_dir,
    )
    if not args.no_prewarm:
        setup["prewarm"] = prewarm(ctx, evaluator, "gradient" in args.method_list)
        print(f"[{kind}] prewarm (untimed): {_prewarm_text(setup['prewarm'])}", flush=True)
    for method in args.method_list:
        if method == "cma" and cma is None:
            continue
        trace = Trace(method, kind)
        t_m = time.perf_counter()
        if method == "gradient":
            run_gradient(ctx, trace)
        elif method == "cma":
            run_cma(ctx, trace, cma)
        elif method == "random":
            run_random(ctx, trace)
        else:
            run_fd(ctx, trace)
        traces.append(trace)
        print(
            f"[{kind}] {LABELS[method]}: held-out {trace.heldout[0]:.4g} → "
            f"{trace.final:.4g} in {trace.total_wall:.1f} s, {trace.iterations} "
            f"iterations, {trace.episodes[-1]} episodes, compile "
            f"{_fmt(trace.compile_s, '.1f')} s ({trace.program_source}); "
            f"{time.perf_counter() - t_m:.0f} s with held-out evaluation; load "
            f"{trace.load_after[0]:.2f}",
            flush=True,
        )
    return setup


def _report(args, traces: list[Trace], setup: dict, load0, t_process: float) -> dict:
    """Print the table and the verdicts; returns what the JSON file holds of them."""
    rows = summarize(traces)
    checks = verdicts(rows)
    for v in checks:
        cold = cold_start_ratio(rows, setup.get(v["param"], {}).get("prewarm"), v["param"])
        if cold is not None:
            v["cold_start_ratio"] = cold
            v["text"] += f"; with both programs' cold compile added: {cold:.3f}"
    print()
    print(format_table(rows))
    for v in checks:
        print(v["text"])
    load1 = os.getloadavg()
    print(
        f"load average {' '.join(f'{x:.2f}' for x in load0)} → "
        f"{' '.join(f'{x:.2f}' for x in load1)} on {os.cpu_count()} CPUs; "
        f"{time.perf_counter() - t_process:.0f} s in all"
    )
    return {
        "setup": setup,
        "rows": rows,
        "targets": checks,
        "load_average": {"start": load0, "end": load1},
    }


def _write(out: Path, args, report: dict, traces, robot, spec, cma, t_process: float) -> None:
    """The JSON file and the figure of the run."""
    import jax

    from nsi_jax.files.report import jsonable, versions, write_text

    from ..report import save_png

    doc = {
        "settings": {k: v for k, v in vars(args).items() if k != "func"},
        "spec": spec.to_dict(),
        "robot": robot.name,
        "setup": report["setup"],
        "rows": report["rows"],
        "targets": report["targets"],
        "traces": [t.to_dict() for t in traces],
        "load_average": report["load_average"],
        "cpus": os.cpu_count(),
        "devices": [str(d) for d in jax.devices()],
        "versions": versions(),
        "cma": None if cma is None else cma.__version__,
        "total_s": time.perf_counter() - t_process,
    }
    write_text(out / JSON_NAME, json.dumps(jsonable(doc), indent=2) + "\n")
    save_png(figure(traces, args.kinds), out / PNG_NAME)
    print(f"wrote {JSON_NAME}, {PNG_NAME} to {out}")


if __name__ == "__main__":
    sys.exit(main())
