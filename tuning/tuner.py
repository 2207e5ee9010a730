"""The tuning loop: fresh minibatches, Adam, held-out evaluation, the best θ, checkpoints.

Step k draws its minibatch from ``fold_in(train_key, k)``, so a run is a pure function of its
settings: a resumed run replays exactly what an uninterrupted one does, bit for bit. Every
``eval_every`` steps (and at the first and last) the current θ is evaluated on a fixed
held-out set (another seed) and the best θ so far is kept; a checkpoint (θ, Adam state, step,
best θ, history) is then written atomically. A non-finite minibatch gradient skips the update
and is counted. Ctrl-C writes a checkpoint of the last finished step and raises
:class:`TuneInterrupted` (the command line says how to resume).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import threading
import time
import warnings
import weakref
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from nsi_jax.errors import ConfigError, NsiJaxError
from nsi_jax.files.report import atomic_write
from nsi_jax.runtime import cache, distributed
from nsi_jax.runtime.program_cache import CachedProgram
from nsi_jax.simulation import engine
from nsi_jax.simulation.layout import EpisodeLayout, episode_mesh, replicate

from . import adam as adam_lib
from .objective import GradOutput, Problem, compiled_combine, compiled_episode_grads, heldout_loss

CHECKPOINT = "checkpoint.npz"
CHECKPOINT_VERSION = 1


class DeviceCountWarning(UserWarning):
    """A checkpoint resumed on another device count: the run goes on, but its result differs
    from an uninterrupted one by float32 rounding (the episodes are split differently)."""


class TuneInterrupted(NsiJaxError):
    """Ctrl-C during tuning; a checkpoint of the last finished step was written."""

    def __init__(self, message: str, checkpoint: Path, step: int):
        super().__init__(message)
        self.checkpoint = checkpoint
        self.step = step


@dataclasses.dataclass(frozen=True)
class TuneSettings:
    """How to tune. steps: Adam steps; batch: episodes per minibatch; heldout: held-out
    episodes; eval_every: steps between held-out evaluations (and checkpoints);
    learning_rate: peak Adam step in θ units (cosine decay to 10 % over the run, 10 % warm-up);
    clip_global_norm: gradient clipping (None: off); seed: minibatch seed (the held-out set
    uses ``seed + 1_000_003``); mode: "reverse" | "forward"."""

    steps: int = 40
    batch: int = 16
    heldout: int = 64
    eval_every: int = 10
    learning_rate: float = 0.5
    clip_global_norm: float | None = 10.0
    seed: int = 0
    mode: str = "reverse"

    def __post_init__(self):
        for f in ("steps", "batch", "heldout", "eval_every"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"{f}: must be a positive integer, got {v!r}")
        if not (math.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise ConfigError(f"learning_rate: must be > 0, got {self.learning_rate}")
        if self.mode not in ("reverse", "forward"):
            raise ConfigError(f"mode: 'reverse' or 'forward', got {self.mode!r}")

    @property
    def heldout_seed(self) -> int:
        return self.seed + 1_000_003

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class TuneState(NamedTuple):
    """Everything a run needs to go on (host side)."""

    theta: Any
    opt_state: adam_lib.AdamState
    step: int  # steps finished
    best_theta: Any
    best_loss: float
    best_step: int
    skipped: int
    history: list  # dicts: step, loss, heldout_loss (at evaluations), wall_s, skipped
    wall_s: float


def optimizer(settings: TuneSettings) -> adam_lib.Optimizer:
    warm = max(1, settings.steps // 10)
    lr = adam_lib.warmup_cosine(
        settings.learning_rate, warm, max(settings.steps, warm + 1), 0.1, 0.1
    )
    return adam_lib.adam(lr, clip_global_norm=settings.clip_global_norm)


def fingerprint(problem: Problem, settings: TuneSettings) -> dict[str, Any]:
    """What a checkpoint must match to be resumed."""
    parts = problem.key_parts()
    return {"problem": parts, "settings": settings.to_dict()}


def _digest(doc: Any) -> str:
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


def place(tree):
    """Host or device values as the tuning programs take them: committed to the device;
    with several devices, replicated on every one (with several processes, jax.distributed,
    as global arrays), like the minibatch gradient that the sharded episodes give."""
    mesh = episode_mesh()
    if mesh is None:
        return jax.device_put(tree, jax.devices()[0])
    return replicate(tree, mesh)


# -- checkpoints ---------------------------------------------------------------------------


def save_checkpoint(path: Path, state: TuneState, fp: dict[str, Any]) -> Path:
    """Write the state atomically (temporary file in the same folder, then rename)."""
    leaves = jax.tree.leaves((state.theta, state.opt_state, state.best_theta))
    meta = {
        "version": CHECKPOINT_VERSION,
        "fingerprint": fp,
        "fingerprint_sha256": _digest(fp),
        "step": state.step,
        "best_loss": state.best_loss,
        "best_step": state.best_step,
        "skipped": state.skipped,
        "history": state.history,
        "wall_s": state.wall_s,
        "devices": len(jax.devices()),
    }
    arrays = {f"leaf_{i:03d}": np.asarray(x) for i, x in enumerate(leaves)}
    arrays["meta_json"] = np.frombuffer(json.dumps(meta, default=str).encode(), np.uint8)
    return atomic_write(path, lambda f: np.savez(f, **arrays))


def load_checkpoint(path: Path, template: TuneState, fp: dict[str, Any]) -> TuneState:
    """Read a checkpoint written for the same problem and settings (ConfigError otherwise)."""
    try:
        with np.load(path) as z:
            meta = json.loads(bytes(z["meta_json"]).decode())
            leaves = [z[k] for k in sorted(k for k in z.files if k.startswith("leaf_"))]
    except Exception as e:
        raise ConfigError(
            f"--resume: cannot read checkpoint '{path}' ({type(e).__name__}: {e}); delete it to "
            "start over"
        ) from None
    if meta.get("version") != CHECKPOINT_VERSION:
        raise ConfigError(f"--resume: '{path}' has checkpoint version {meta.get('version')!r}")
    if meta.get("fingerprint_sha256") != _digest(fp):
        theirs = meta.get("fingerprint", {})
        diff = _first_difference(theirs, fp)
        raise ConfigError(
            f"--resume: checkpoint '{path}' was written for another robot or setting "
            f"({diff}); resume with the same options, or use a new --out"
        )
    treedef = jax.tree.structure((template.theta, template.opt_state, template.best_theta))
    if len(leaves) != treedef.num_leaves:
        raise ConfigError(f"--resume: checkpoint '{path}' does not match this parameterization")
    theirs, ours = meta.get("devices"), len(jax.devices())
    if theirs is not None and theirs != ours:
        warnings.warn(
            f"--resume: checkpoint '{path}' was written with {theirs} devices, this process has "
            f"{ours}: the result will differ from an uninterrupted run by float32 rounding; "
            f"for the same bits, resume with NSI_JAX_CPU_DEVICES={theirs}",
            DeviceCountWarning,
            stacklevel=2,
        )
    theta, opt_state, best = place(jax.tree.unflatten(treedef, leaves))
    return TuneState(
        theta=theta,
        opt_state=opt_state,
        step=int(meta["step"]),
        best_theta=best,
        best_loss=float(meta["best_loss"]),
        best_step=int(meta["best_step"]),
        skipped=int(meta["skipped"]),
        history=list(meta["history"]),
        wall_s=float(meta["wall_s"]),
    )


def _first_difference(a: Any, b: Any, where: str = "") -> str:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b or _digest(a[k]) != _digest(b[k]):
                return _first_difference(a.get(k), b.get(k), f"{where}.{k}" if where else k)
    return f"{where}: checkpoint has {_short(a)}, this run {_short(b)}"


def _short(x: Any) -> str:
    s = json.dumps(x, default=str)
    return s if len(s) <= 60 else s[:57] + "..."


# -- the loop ------------------------------------------------------------------------------


class _Background:
    """``fn()`` running on a daemon thread; :meth:`result` waits for it (re-raising what it
    raised). The tuner computes the first step's gradient this way while it evaluates the start
    gains, so that the two programs (the gradient, the episode program) compile at the same time
    on two cores instead of one after the other; the result is the same as computed in line."""

    def __init__(self, fn: Callable[[], Any], name: str):
        self._out: dict[str, Any] = {}
        self._thread = threading.Thread(target=self._run, args=(fn,), name=name, daemon=True)
        self._thread.start()

    def _run(self, fn: Callable[[], Any]) -> None:
        try:
            self._out["value"] = fn()
        except BaseException as e:  # handed to the caller of result()
            self._out["error"] = e

    def result(self) -> Any:
        self._thread.join()
        if "error" in self._out:
            raise self._out["error"]
        return self._out["value"]


# The gradient programs that some tuner holds, by (program problem, mode, folder):
# a second tuner of the same problem (a CVaR one, a shorter run, a resumed one) runs the
# executable the first one loaded instead of loading a copy of its own (about 0.5 GB each).
# Weak values: a program goes with the last tuner that holds it.
_GRAD_PROGRAMS: weakref.WeakValueDictionary = weakref.WeakValueDictionary()


def grad_program(problem: Problem, mode: str, directory: Path | None) -> CachedProgram:
    """The per-episode gradient program of ``problem`` (any risk measure and sampled ranges:
    :meth:`~tuning.objective.Problem.program_problem`) through the serialized-program cache in
    ``directory``, shared by every tuner of this process that holds it."""
    shared = problem.program_problem()
    key = (shared, mode, directory)
    program = _GRAD_PROGRAMS.get(key)
    if program is None:
        program = CachedProgram(
            compiled_episode_grads(shared, mode),
            f"grad-{problem.robot.name}",
            dict(shared.key_parts(), mode=mode),
            directory,
        )
        _GRAD_PROGRAMS[key] = program
    return program


def _adam_step(opt: adam_lib.Optimizer, theta, opt_state, grad):
    """θ and the optimizer state after one update with ``grad``."""
    updates, new_state = opt.update(grad, opt_state, theta)
    return adam_lib.apply_updates(theta, updates), new_state


class Tuner:
    """Programs and state of one tuning run (see the module docstring)."""

    def __init__(self, problem: Problem, settings: TuneSettings, program_dir="auto"):
        self.problem = problem
        self.settings = settings
        self.opt = optimizer(settings)
        self.program_dir = cache.program_dir() if program_dir == "auto" else program_dir
        # several processes (jax.distributed): every device of every process; episodes are
        # global arrays, θ is replicated; each process loads the serialized programs itself
        self.multiprocess = jax.process_count() > 1
        ndev = len(jax.devices())
        if self.multiprocess and settings.batch % ndev:
            raise ConfigError(
                f"batch: {settings.batch} episodes do not split over the {ndev} devices of "
                f"{jax.process_count()} processes; use a multiple of {ndev}"
            )
        # one process: a batch that does not split over the devices is padded (and masked)
        self.layout = EpisodeLayout.over_devices(settings.batch)
        p = problem
        # the expensive program (per-episode gradients) does not depend on the risk measure
        # nor on the sampled ranges: one serialized entry serves mean and CVaR tuning and
        # specs that differ only in their ranges; the risk weighting is a tiny program
        self.grad_program = grad_program(p, settings.mode, self.program_dir)
        self._combine = compiled_combine(p.risk)
        self.sample = engine.sample_program(p.robot, p.spec, self.program_dir)
        # a function of the optimizer, not a method: a jitted bound method would keep this
        # tuner (and its gradient program's memory) alive in a reference cycle until the
        # garbage collector next runs
        self._update = jax.jit(functools.partial(_adam_step, self.opt))
        self._to_gains = jax.jit(p.param.to_gains)
        self.train_key = jax.random.key(settings.seed)
        self.heldout_key = jax.random.key(settings.heldout_seed)
        self._at = "of the start gains"  # what evaluate() evaluates, for distributed.doing

    def gains(self, theta):
        return self._to_gains(theta)

    def minibatch(self, step: int):
        key = jax.random.fold_in(self.train_key, step)
        if self.multiprocess:  # each process samples the episodes of its own devices
            return distributed.shard_from_local(
                lambda a, b: self.sample(key, jnp.arange(a, b)),
                self.settings.batch,
                self.layout.sharding,
            )
        return self.layout.sample(self.sample, key)

    def minibatch_gradient(self, theta, episodes, valid) -> GradOutput:
        """Loss and gradient of θ on ``episodes`` under the problem's risk measure."""
        if self.multiprocess:
            # per-episode gradients stay on each process's devices (no collective); the
            # weighted sum spans the processes, so it starts together
            per_episode = self.grad_program(theta, episodes)
            return distributed.run_together(self._combine, per_episode, place(valid))
        return self._combine(self.grad_program(theta, episodes), valid)

    def gradient(self, theta, step: int) -> GradOutput:
        return self.minibatch_gradient(theta, self.minibatch(step), self.layout.valid())

    def evaluate(self, theta) -> tuple[float, Any]:
        """Held-out loss and the simulation result of θ on the fixed held-out set."""
        p = self.problem
        with distributed.context(f"tune held-out evaluation {self._at}"):
            res = engine.simulate(
                p.robot,
                self.gains(theta),
                p.spec,
                self.heldout_key,
                self.settings.heldout,
                config=p.config,
                chunk_size=self.settings.heldout,
                decimate=p.decimate,
                program_dir=self.program_dir,
            )
        loss, _ = heldout_loss(p, res.metrics)
        return loss, res

    def initial_state(self, theta0) -> TuneState:
        # committed to the device, like what the jitted update returns: the gradient program is
        # then called with the same argument placement at every step (one compile, not two)
        theta0 = place(jax.tree.map(jnp.asarray, theta0))
        opt_state = self.opt.init(theta0)
        if self.multiprocess:  # every leaf a global array (the step count too)
            opt_state = place(opt_state)
        return TuneState(
            theta=theta0,
            opt_state=opt_state,
            step=0,
            best_theta=theta0,
            best_loss=math.inf,
            best_step=-1,
            skipped=0,
            history=[],
            wall_s=0.0,
        )

    def _evaluate_start(self, state: TuneState) -> TuneState:
        """The start point's held-out loss (the "before"), as best so far."""
        loss, _ = self.evaluate(state.theta)
        state = state._replace(best_loss=loss, best_step=0, best_theta=state.theta)
        state.history.append({"step": 0, "heldout_loss": loss, "wall_s": 0.0})
        return state

    def _step(self, state: TuneState, out: GradOutput, wall_s: float) -> tuple[TuneState, dict]:
        """Step ``state.step + 1`` from its minibatch gradient ``out`` (skipped if non-finite),
        with the held-out evaluation where one is due; returns the state and its history entry."""
        s, k = self.settings, state.step
        loss = float(out.loss)
        finite = bool(
            np.isfinite(loss)
            and all(np.all(np.isfinite(np.asarray(g))) for g in jax.tree.leaves(out.grad))
        )
        theta, opt_state, skipped = state.theta, state.opt_state, state.skipped
        if finite:
            theta, opt_state = self._update(theta, opt_state, out.grad)
        else:
            skipped += 1
        entry = {
            "step": k + 1,
            "loss": loss if np.isfinite(loss) else None,
            "nonfinite_episodes": int(out.nonfinite_episodes),
            "wall_s": wall_s,
            "skipped": skipped,
        }
        state = state._replace(
            theta=theta, opt_state=opt_state, step=k + 1, skipped=skipped, wall_s=wall_s
        )
        if (k + 1) % s.eval_every == 0 or k + 1 == s.steps:
            h_loss, _ = self.evaluate(theta)
            entry["heldout_loss"] = h_loss
            if h_loss < state.best_loss:
                state = state._replace(best_loss=h_loss, best_step=k + 1, best_theta=theta)
        state.history.append(entry)
        return state, entry

    def run(
        self,
        state: TuneState,
        checkpoint: Path | None = None,
        on_step: Callable[[TuneState, dict], None] | None = None,
    ) -> TuneState:
        """Run from ``state`` to ``settings.steps``; returns the final state (best θ inside).
        A checkpoint is written after the start evaluation and after every evaluated step."""
        s = self.settings
        fp = fingerprint(self.problem, s)
        if self.multiprocess and not distributed.is_writer():
            checkpoint = None  # process 0 writes the checkpoints
        t_start = time.perf_counter() - state.wall_s
        first: _Background | None = None
        try:
            if state.step == 0 and state.best_step < 0:  # evaluate the start point (the "before")
                if not self.multiprocess and s.steps > 0:  # step 1's gradient meanwhile
                    first = self._first_step_in_background(state.theta)
                state = self._evaluate_start(state)
                if checkpoint is not None:
                    save_checkpoint(checkpoint, state, fp)
            while state.step < s.steps:
                k = state.step
                distributed.doing(f"tune step {k + 1}/{s.steps}")
                self._at = f"after step {k + 1}/{s.steps}"
                out = first.result() if first is not None else self.gradient(state.theta, k)
                first = None
                state, entry = self._step(state, out, time.perf_counter() - t_start)
                if checkpoint is not None and "heldout_loss" in entry:
                    save_checkpoint(checkpoint, state, fp)
                if on_step is not None:
                    on_step(state, entry)
        except KeyboardInterrupt:
            if checkpoint is None:
                raise
            raise self._interrupted(state, checkpoint, fp) from None
        return state

    def _first_step_in_background(self, theta0) -> _Background:
        """Step 1's gradient on a thread of its own, its program traced here first (when it is
        not in the cache folder yet): the start evaluation then traces its own program while
        the gradient compiles, instead of sharing the interpreter lock with the gradient's
        trace, which is the longer path to step 1."""
        episodes = self.minibatch(0)
        self.grad_program.trace_ahead(theta0, episodes)
        valid = self.layout.valid()
        return _Background(
            lambda: self.minibatch_gradient(theta0, episodes, valid), "nsi_jax-first-step"
        )

    def _interrupted(self, state: TuneState, checkpoint: Path, fp: dict) -> TuneInterrupted:
        """Ctrl-C: the last finished step's checkpoint, and the error that says so. Before the
        start point's evaluation finished, the state is the initial one: its checkpoint
        resumes by evaluating the start point again."""
        save_checkpoint(checkpoint, state, fp)
        where = (
            "before step 1 (evaluating the start gains on the held-out set)"
            if state.best_step < 0
            else f"after step {state.step} of {self.settings.steps}"
        )
        return TuneInterrupted(
            f"interrupted {where}; checkpoint written to '{checkpoint}'", checkpoint, state.step
        )
