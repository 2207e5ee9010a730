"""A tuning run as functions: what ``nsi-jax tune`` does, callable from Python or a notebook.

:class:`TuneJob` holds everything a tune depends on; :func:`tune_into` runs it and writes
``gains.yaml`` (canonical format, provenance in ``meta``), ``metrics.json`` (``heldout.before``
/ ``heldout.after`` on the same episodes, history, timings), ``loss.png``, ``before_after.png``
and ``checkpoint.npz`` into a folder. The steps it is made of (:func:`make_tuner`,
:func:`resume_state`, :func:`run_steps`, :func:`evaluate`, :func:`write_outputs`) are what the
command line calls, between its own checks, processes and messages.
"""

from __future__ import annotations

import dataclasses
import gc
import json
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

OUTPUTS = ("gains.yaml", "metrics.json", "loss.png", "before_after.png")


@dataclasses.dataclass(frozen=True)
class TuneJob:
    """What a tune depends on.

    Attributes:
      robot: the :class:`nsi_jax.Robot`.
      spec: the episodes (:class:`nsi_jax.simulation.episodes.EpisodeSpec`).
      objective: the loss weights (:class:`tuning.objective.ObjectiveSpec`).
      param: θ ⇄ gains (:class:`tuning.params.Parameterization`).
      settings: steps, batch, held-out size, learning rate, seed, gradient mode
        (:class:`tuning.tuner.TuneSettings`).
      start: the gains the tune starts from (and compares against).
      risk: ``mean`` or ``cvar:ALPHA``.
      family: a robot-side controller's family (its law is simulated), or None for nsi_jax's.
      family_options: that family's resolved law options.
    """

    robot: Any
    spec: Any
    objective: Any
    param: Any
    settings: Any
    start: Any
    risk: str = "mean"
    family: str | None = None
    family_options: Mapping | None = None

    @property
    def config(self):
        """The controller config of the family's law (None for nsi_jax's own)."""
        if self.family is None:
            return None
        from nsi_jax.files import families

        return families.family_config(self.family, self.family_options)


class HeldOut(NamedTuple):
    """Held-out losses and episode results of the start gains and of the best θ."""

    loss_before: float
    before: Any
    loss_after: float
    after: Any


def make_tuner(job: TuneJob):
    """The :class:`tuning.tuner.Tuner` of ``job``."""
    from . import objective as obj
    from .tuner import Tuner

    problem = obj.make_problem(
        job.robot, job.param, job.spec, job.objective, config=job.config, risk=job.risk
    )
    return Tuner(problem, job.settings)


def resume_state(tuner, state, checkpoint: Path):
    """``state`` as saved in ``checkpoint`` (refused if it is another problem's); a changed
    device count is said on stderr in one line."""
    import warnings

    from .tuner import DeviceCountWarning, fingerprint, load_checkpoint

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", DeviceCountWarning)
        state = load_checkpoint(checkpoint, state, fingerprint(tuner.problem, tuner.settings))
    for w in caught:
        if issubclass(w.category, DeviceCountWarning):
            print(f"nsi-jax: warning: {w.message}", file=sys.stderr)
        else:  # anything else as Python shows it
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return state


def run_steps(tuner, state, checkpoint: Path, progress: bool = True):
    """Run the Adam steps from ``state`` (a progress bar on stderr unless ``progress`` is
    False); returns the final state and ``{"first_step_incl_compile_s": ...}``. Raises
    :class:`tuning.tuner.TuneInterrupted` on Ctrl-C (the checkpoint holds the last step)."""
    from nsi_jax.files.report import preload_plotting

    bar = _bar(tuner.settings.steps, state.step, enabled=progress)
    timings = {"first_step_incl_compile_s": None}

    def on_step(st, entry):
        if timings["first_step_incl_compile_s"] is None:
            timings["first_step_incl_compile_s"] = entry["wall_s"]
            bar.set_description("tuning")
        post = {"loss": f"{entry['loss']:.4g}" if entry["loss"] is not None else "nan"}
        if "heldout_loss" in entry:
            post["held-out"] = f"{entry['heldout_loss']:.4g}"
        bar.set_postfix(post, refresh=False)
        bar.update(1)

    preload_plotting()  # loss.png and before_after.png are drawn after the run
    try:
        state = tuner.run(state, checkpoint=checkpoint, on_step=on_step)
    finally:
        bar.close()
    return state, timings


def _bar(total: int, initial: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(
        total=total,
        initial=initial,
        unit="step",
        desc="compiling + first step",
        disable=not enabled,
        file=sys.stderr,
        dynamic_ncols=True,
    )


def evaluate(tuner, theta0, state) -> HeldOut:
    """Held-out before (the start θ) and after (the best θ), on the same episodes."""
    loss_before, res_before = tuner.evaluate(theta0)
    loss_after, res_after = tuner.evaluate(state.best_theta)
    return HeldOut(loss_before, res_before, loss_after, res_after)


def provenance(job: TuneJob, state, before: dict, after: dict, on_bounds: list) -> dict:
    """``gains.yaml``'s ``meta``: how the gains were made (plain JSON data)."""
    import nsi_jax
    from nsi_jax.files.report import jsonable

    s, param = job.settings, job.param
    meta = {
        "nsi_jax": nsi_jax.__version__,
        "tool": "nsi-jax tune",
        "seed": s.seed,
        "heldout_seed": s.heldout_seed,
        "settings": s.to_dict(),
        "parameterization": {"kind": param.kind, "freeze": sorted(param.freeze)},
        **(
            {"family": job.family, "family_options": job.family_options}
            if job.family is not None
            else {}
        ),
        "risk": job.risk,
        "best_step": state.best_step,
        "spec": job.spec.to_dict(),
        "objective": job.objective.to_dict(),
        "heldout": {"before": before, "after": after},
        "at_bounds": on_bounds,
    }
    return json.loads(json.dumps(jsonable(meta)))


def write_outputs(
    out: Path, job: TuneJob, tuner, state, held: HeldOut, timings: dict, t_process: float
) -> list[str]:
    """Print the before/after table (and the gains on a bound), then write ``gains.yaml``,
    ``metrics.json``, ``loss.png`` and ``before_after.png`` into ``out``; returns their names.
    ``t_process``: ``time.perf_counter()`` at the start of the run."""
    import jax

    from nsi_jax.files.gains_io import save_gains
    from nsi_jax.files.report import jsonable, versions, write_text

    from . import report
    from .params import at_bounds

    before = report.summary(held.loss_before, held.before.metrics)
    after = report.summary(held.loss_after, held.after.metrics)
    print(report.table(before, after))
    on_bounds = at_bounds(job.param, state.best_theta)
    if on_bounds:
        print(
            "on a bound (the tune traded these away or wanted more than the bounds allow): "
            + "; ".join(on_bounds)
        )
    meta = provenance(job, state, before, after, on_bounds)
    tuned = tuner.gains(state.best_theta)
    save_gains(out / "gains.yaml", tuned, job.robot, overwrite=True, meta=meta)
    doc = {
        "heldout": {"before": before, "after": after},
        "best_step": state.best_step,
        "skipped_steps": state.skipped,
        "history": state.history,
        "settings": job.settings.to_dict(),
        "robot": job.robot.name,
        "versions": versions(),
        "devices": [str(d) for d in jax.devices()],
        "timings_s": {
            "process": time.perf_counter() - t_process,
            "tuning_loop": state.wall_s,
            **timings,
        },
    }
    write_text(out / "metrics.json", json.dumps(jsonable(doc), indent=2) + "\n")
    report.save_png(report.loss_figure(state.history), out / "loss.png")
    report.save_png(
        report.before_after_figure(held.before, held.after, ("start gains", "tuned")),
        out / "before_after.png",
    )
    # matplotlib's text layout leaves reference cycles (pyparsing's exceptions and their
    # tracebacks) that hold the frames that called it, this one and its callers: collected now,
    # the tuner and the simulation results go as soon as the caller drops them, not at the
    # garbage collector's next pass (a tuner's gradient program is about 0.5 GB resident)
    gc.collect()
    return list(OUTPUTS)


def tune_into(
    out_dir: str | Path,
    job: TuneJob,
    *,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
) -> HeldOut:
    """Run ``job`` and write its outputs into ``out_dir`` (new or empty unless ``overwrite``;
    its checkpoint.npz is continued with ``resume``); returns the :class:`HeldOut` figures.
    One process; turn the caches on first (:func:`nsi_jax.runtime.cache.enable`) to reuse compiled
    programs."""
    from nsi_jax.cli.options import check_out_dir

    from .tuner import CHECKPOINT

    t_process = time.perf_counter()
    out = Path(out_dir).expanduser()
    if not resume:  # before anything slow
        check_out_dir(out, overwrite)
    tuner = make_tuner(job)
    theta0 = job.param.init_theta(job.start)
    state = tuner.initial_state(theta0)
    if resume:
        state = resume_state(tuner, state, out / CHECKPOINT)
    state, timings = run_steps(tuner, state, out / CHECKPOINT, progress=progress)
    held = evaluate(tuner, theta0, state)
    write_outputs(out, job, tuner, state, held, timings, t_process)
    return held
