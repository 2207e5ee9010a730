"""The tuning objective: a per-episode loss from the engine's in-scan accumulators, aggregated
over a minibatch of episodes by mean or CVaR, and its gradient through the closed loop.

Per episode (no per-step histories; everything comes from
:class:`nsi_jax.simulation.metrics.EpisodeMetrics`):

``L = w_p (e_p/s_p)² + w_r (e_r/s_r)² + w_n (e_n/s_n)² + w_e (τ̇_rel/s_e)² + w_s X + w_l Y
+ w_d (1 − c)``

* e_p, e_r, e_n: RMS position [m], rotation [rad] and null-space [rad] error over the episode.
  An episode that diverged counts its missing steps at the divergence threshold
  (``e_p² ← c·e_p² + (1 − c)·diverge_error_m²``, c = completed fraction), so it is never
  better than one that held on.
* τ̇_rel: RMS over steps and joints of the torque rate relative to each joint's torque limit
  [1/s] (the effort term: what a stiff, noisy or delayed loop costs the motors).
* X: mean over steps of Σ_j max(|τ_cmd,j|/τ_max,j − 0.9, 0)², the commanded torque before
  clipping (a smooth saturation penalty with a gradient even while the torque is clipped).
* Y: mean over steps of Σ_j max(|Δτ_req,j|/Δτ_max − 0.9, 0)², the change per step the law
  asked for before the torque-rate limit over the limit's largest change (1 Nm per 1 ms step
  at Franka's 1000 Nm/s): the same smooth penalty for the rate limiter, which holds the
  command back without a word on the robot (and with a zero gradient in the limited command).
* w_d (1 − c): a flat penalty for the steps lost to divergence.

The gradient is computed per episode (``vmap`` of ``value_and_grad``; costs the same as the
gradient of the sum) by one compiled program that does not depend on the risk measure, then
combined outside it with the risk weights (∂ aggregate / ∂ loss_i: 1/B for the mean, 1/k on
the worst k for CVaR): mean and CVaR tuning of the same problem compile the expensive program
once. An episode whose gradient is not finite (it blew up inside the step) contributes zero
and is counted, so one bad episode never turns the minibatch gradient into NaN.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from nsi_jax.errors import ConfigError
from nsi_jax.law.controller import ControllerConfig
from nsi_jax.plant.robot import Robot
from nsi_jax.runtime.config import from_dict, to_dict
from nsi_jax.runtime.jit import program_builder, program_jit
from nsi_jax.runtime.tree_data import register_tree_class
from nsi_jax.simulation import loop
from nsi_jax.simulation.episodes import (
    EpisodeSpec,
    PushSpec,
    RandomizationSpec,
    SensingSpec,
    TimingSpec,
    program_spec,
)
from nsi_jax.simulation.metrics import EpisodeMetrics

from .params import Parameterization, Theta
from .risk import Risk, aggregate, parse_risk

# The default tuning scenario: the engine's default pushes on the links from the elbow outward,
# plus what a real torque loop has: 0-2 ms of delay, joint velocity noise, a payload the
# controller does not know, torque limits and Franka's 1000 Nm/s torque-rate limiter.
DEFAULT_SPEC = EpisodeSpec(
    timing=TimingSpec(duration_s=1.0),
    pushes=PushSpec(count=1, force_N=(10.0, 40.0), onset_s=(0.1, 0.5), duration_s=(0.05, 0.2)),
    randomization=RandomizationSpec(payload_mass_kg=(0.0, 1.0), payload_com_m=0.05),
    sensing=SensingSpec(
        delay_steps=(0, 2),
        q_noise_rad=1e-4,
        qdot_noise_rad_s=5e-3,
        saturate=True,
        torque_rate_limit_Nm_per_s=1000.0,
    ),
)


@dataclasses.dataclass(frozen=True)
class ObjectiveSpec:
    """Weights and scales of the per-episode loss (module docstring); YAML section
    ``objective``. Scales are the error that costs as much as the weight: 1 mm, 0.01 rad of
    rotation, 0.05 rad of posture drift, a torque rate of 1 torque limit per second.

    The rotation scale makes a rotation cost what it moves a tool point: 0.01 rad (0.57°) at a
    10 cm lever (a gripper's fingertips from the flange) is 1 mm, the position scale. With 1°
    instead, a degree weighed like a millimetre, i.e. like a point 5.7 cm from the flange, and
    tunes traded orientation for effort (robot-side rotational stiffness ending on its floor).
    """

    position_scale_m: float = 1e-3
    rotation_scale_rad: float = 0.01
    null_scale_rad: float = 0.05
    effort_scale_per_s: float = 1.0
    w_position: float = 1.0
    w_rotation: float = 1.0
    w_null: float = 0.1
    w_effort: float = 1.0
    w_saturation: float = 100.0
    w_rate_limit: float = 1000.0
    w_divergence: float = 100.0

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            ok = v > 0 if f.name.endswith(("_m", "_rad", "_s")) else v >= 0
            if not (isinstance(v, (int, float)) and np.isfinite(v) and ok):
                need = "> 0" if f.name.endswith(("_m", "_rad", "_s")) else ">= 0"
                raise ConfigError(f"objective.{f.name}: must be a finite number {need}, got {v!r}")

    @staticmethod
    def from_dict(data: dict) -> ObjectiveSpec:
        return from_dict(ObjectiveSpec, data, where="objective")

    @staticmethod
    def from_yaml(path) -> ObjectiveSpec:
        """The weights of a YAML file: the keys at the top, or under ``objective:`` (then
        alone); an empty file gives the defaults. ConfigError names the file and the key."""
        from collections.abc import Mapping

        from nsi_jax.files.gains_io import read_yaml

        data = read_yaml(path, "objective file") or {}
        if isinstance(data, Mapping) and "objective" in data:
            if len(data) > 1:
                others = sorted(str(k) for k in data if k != "objective")
                raise ConfigError(
                    f"{path}: unknown key(s) {others} beside 'objective'; put every weight "
                    "under objective:"
                )
            data = data["objective"]
            if data is not None and not isinstance(data, Mapping):
                raise ConfigError(f"{path}: objective: expected a mapping of weights and scales")
        if not isinstance(data, Mapping):
            raise ConfigError(f"{path}: expected a mapping of objective weights and scales")
        try:
            return ObjectiveSpec.from_dict(dict(data or {}))
        except ConfigError as e:
            raise ConfigError(f"{path}: {e}") from e

    def to_dict(self) -> dict:
        return to_dict(self)


@register_tree_class  # in the outputs of the stored gradient and loss programs
class LossTerms(NamedTuple):
    """Per-episode loss and its parts (leading batch axis when batched)."""

    loss: jax.Array
    position: jax.Array
    rotation: jax.Array
    null: jax.Array
    effort: jax.Array
    saturation: jax.Array
    rate_limit: jax.Array
    divergence: jax.Array


def episode_loss(m: EpisodeMetrics, objective: ObjectiveSpec, diverge_error_m: float) -> LossTerms:
    """The loss of one episode (or a batch: elementwise) from its metrics."""
    o = objective
    c = m.completed_fraction
    pos_ms = c * m.rms_pos_m**2 + (1.0 - c) * diverge_error_m**2
    position = o.w_position * pos_ms / o.position_scale_m**2
    rotation = o.w_rotation * (m.rms_rot_rad / o.rotation_scale_rad) ** 2
    null = o.w_null * (m.rms_null_rad / o.null_scale_rad) ** 2
    effort = o.w_effort * (m.rms_tau_rate_rel_s / o.effort_scale_per_s) ** 2
    saturation = o.w_saturation * m.torque_excess
    rate_limit = o.w_rate_limit * m.rate_limit_excess
    divergence = o.w_divergence * (1.0 - c)
    loss = position + rotation + null + effort + saturation + rate_limit + divergence
    return LossTerms(loss, position, rotation, null, effort, saturation, rate_limit, divergence)


@register_tree_class  # the output of the stored gradient program
class EpisodeGrads(NamedTuple):
    """What the compiled gradient program returns for a minibatch (leading batch axis B):
    per-episode loss, gradient w.r.t. θ (a θ-shaped tree of (B, ...) leaves) and loss terms.
    Independent of the risk measure, so mean and CVaR tuning share one compiled program."""

    loss: jax.Array
    grad: Any
    terms: LossTerms


class GradOutput(NamedTuple):
    """One minibatch: aggregated loss, gradient w.r.t. θ, per-episode terms, bad-gradient
    count (episodes whose own gradient was not finite and was left out)."""

    loss: jax.Array
    grad: Any
    terms: LossTerms
    nonfinite_episodes: jax.Array


@dataclasses.dataclass(frozen=True)
class Problem:
    """Everything static about a tuning problem (hashable: close over it in jit)."""

    robot: Robot
    param: Parameterization
    spec: EpisodeSpec
    objective: ObjectiveSpec = ObjectiveSpec()
    config: ControllerConfig = ControllerConfig()
    risk: Risk = Risk("mean")
    decimate: int = 10

    def program_problem(self) -> Problem:
        """The same problem as the per-episode gradient program depends on: the default risk
        measure (risk weighting happens outside it, :func:`combine`) and the spec without the
        ranges only the sampler reads (:func:`~nsi_jax.simulation.episodes.program_spec`): a
        mean and a CVaR tuning, or tunings on specs that differ only in those ranges, share
        the program."""
        return dataclasses.replace(self, risk=Risk("mean"), spec=program_spec(self.spec))

    def key_parts(self) -> dict[str, Any]:
        """What the traced programs depend on (for the serialized-program cache)."""
        from nsi_jax.runtime.digests import robot_digest

        return {
            "tuning_source": _TUNING_SOURCE,
            "robot": robot_digest(self.robot),
            "param": repr(self.param),
            "spec": self.spec.to_dict(),
            "objective": self.objective.to_dict(),
            "config": dataclasses.asdict(self.config),
            "risk": str(self.risk),
            "decimate": self.decimate,
        }


def _tuning_source() -> str:
    """Digest of the tuning code that the gradient program traces (fixed at import)."""
    from pathlib import Path

    from nsi_jax.runtime.digests import package_digest

    # the command line, its steps, the reports, the identification's recovery script
    untraced = ("cli.py", "run.py", "report.py", "identify_recovery.py")
    return package_digest(
        Path(__file__).resolve().parent, skip_names=untraced, skip_dirs=("benchmarks", "commands")
    )


_TUNING_SOURCE = _tuning_source()


def _tree_all_finite(tree) -> jax.Array:
    leaves = jax.tree.leaves(tree)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))


#: Reverse mode checkpoints each control step while the carries it keeps (one per step and
#: episode, :func:`nsi_jax.simulation.loop.carry_bytes`) fit in this many bytes, else each
#: window of ``decimate`` steps (``decimate`` times less memory, each step evaluated once more).
STEP_CARRIES_MAX_BYTES = 2**30


def reverse_remat(problem: Problem, episodes: int) -> str:
    """The checkpointing of a reverse-mode gradient over ``episodes`` episodes: "step" where
    its stored carries fit in :data:`STEP_CARRIES_MAX_BYTES`, else "window"."""
    per_step = loop.carry_bytes(problem.robot, problem.spec)
    stored = per_step * problem.spec.timing.steps * episodes
    return "step" if stored <= STEP_CARRIES_MAX_BYTES else "window"


def episode_grads_fn(problem: Problem, mode: str = "reverse") -> Callable:
    """``(θ, episodes (B,)) -> EpisodeGrads``: each episode's loss and gradient (pure; jit it
    at the edge). The risk measure does not enter: :func:`combine` weights the episodes.

    mode: "reverse" (``jax.checkpoint`` around each step, or each window of steps where the
    batch's carries would not fit: :func:`reverse_remat`, decided when traced, from the batch
    size) or "forward" (``jacfwd`` over the free parameters; cheaper only for very few
    parameters).
    """
    if mode not in ("reverse", "forward"):
        raise ConfigError(f"mode: 'reverse' or 'forward', got {mode!r}")
    p = problem

    def loss_of(run: Callable) -> Callable:
        def one(theta: Theta, ep) -> tuple[jax.Array, LossTerms]:
            out = run(p.param.to_gains(theta), ep)
            terms = episode_loss(out.metrics, p.objective, p.spec.diverge_error_m)
            return terms.loss, terms

        return one

    if mode == "reverse":

        def reverse(theta: Theta, episodes) -> EpisodeGrads:
            count = jax.tree.leaves(episodes)[0].shape[0]
            remat = reverse_remat(p, count)
            run = loop.episode_fn(p.robot, p.spec, p.config, p.decimate, remat=remat)
            return _per_copy_gradients(loss_of(run))(theta, episodes)

        return reverse

    one = loss_of(loop.episode_fn(p.robot, p.spec, p.config, p.decimate))

    def per_episode(theta, ep):
        return _jacfwd_with_aux(one, theta, ep)

    def f(theta: Theta, episodes) -> EpisodeGrads:
        (losses, terms), grads = jax.vmap(per_episode, in_axes=(None, 0))(theta, episodes)
        return EpisodeGrads(loss=losses, grad=grads, terms=terms)

    return f


def _per_copy_gradients(one: Callable) -> Callable:
    """Reverse mode: each episode's gradient as the gradient of the summed losses w.r.t. its
    own copy of θ (episode i depends on copy i only, so it is exactly ∂loss_i/∂θ).

    Equal to ``vmap(grad(one))``, but the batch axis is added before differentiation, so JAX
    differentiates the batched rollout instead of batching its backward scans: there the
    gradient accumulators start as (unbatched) zeros and become per-episode after one step,
    and vmap's scan rule batches each backward scan again to find that out (the tests' short
    Panda problem: tracing 35-39 -> 28-29 s in three alternating pairs; values equal to
    float32 rounding, ~2e-6 relative).
    """

    def total(thetas: Theta, episodes):
        losses, terms = jax.vmap(one)(thetas, episodes)
        return jnp.sum(losses), (losses, terms)

    def f(theta: Theta, episodes) -> EpisodeGrads:
        count = jax.tree.leaves(episodes)[0].shape[0]
        thetas = jax.tree.map(lambda x: jnp.broadcast_to(x, (count, *jnp.shape(x))), theta)
        (_, (losses, terms)), grads = jax.value_and_grad(total, has_aux=True)(thetas, episodes)
        return EpisodeGrads(loss=losses, grad=grads, terms=terms)

    return f


def combine(per_episode: EpisodeGrads, valid: jax.Array, risk: str | Risk = "mean") -> GradOutput:
    """The minibatch loss and gradient from per-episode ones (pure).

    The weights are ∂ aggregate / ∂ loss_i (1/B for the mean, 1/k on the worst k for CVaR).
    Episodes left out by ``valid``, with a non-finite loss, or with a non-finite gradient
    (counted in ``nonfinite_episodes``) get weight 0 and never reach the sum, so one bad
    episode cannot turn the minibatch gradient into NaN.
    """
    losses, grads = per_episode.loss, per_episode.grad
    finite = jax.vmap(_tree_all_finite)(grads) & jnp.isfinite(losses)
    usable = valid & jnp.isfinite(losses)
    safe_losses = jnp.where(usable, losses, 0.0)
    value = aggregate(safe_losses, risk, usable)
    weights = jax.grad(lambda x: aggregate(x, risk, usable))(jax.lax.stop_gradient(safe_losses))
    weights = jnp.where(finite & valid, weights, 0.0)

    def weighted_sum(g):
        g = jnp.where(finite.reshape((-1,) + (1,) * (g.ndim - 1)), g, 0.0)
        return jnp.tensordot(weights, g, axes=1)

    grad = jax.tree.map(weighted_sum, grads)
    bad = jnp.sum((valid & ~finite).astype(jnp.int32))
    return GradOutput(loss=value, grad=grad, terms=per_episode.terms, nonfinite_episodes=bad)


def _jacfwd_with_aux(fn, theta, ep):
    """Forward-mode value and gradient of a scalar ``fn(θ, ep) -> (loss, aux)``."""
    leaves, treedef = jax.tree.flatten(theta)
    sizes = [int(np.prod(x.shape)) for x in leaves]
    total = sum(sizes)
    flat = jnp.concatenate([jnp.ravel(x) for x in leaves])

    def unflat(v):
        parts, i = [], 0
        for x, s in zip(leaves, sizes, strict=True):
            parts.append(v[i : i + s].reshape(x.shape))
            i += s
        return jax.tree.unflatten(treedef, parts)

    def scalar(v):
        loss, aux = fn(unflat(v), ep)
        return loss, aux

    def jvp(t):
        (loss, aux), (dloss, _) = jax.jvp(scalar, (flat,), (t,))
        return loss, aux, dloss

    eye = jnp.eye(total, dtype=flat.dtype)
    losses, auxes, d = jax.vmap(jvp)(eye)
    aux = jax.tree.map(lambda a: a[0], auxes)
    return (losses[0], aux), unflat(d)


def loss_fn(problem: Problem) -> Callable:
    """Forward only: ``(θ, episodes, valid) -> (aggregated loss, LossTerms (B,))``."""
    p = problem
    run = jax.vmap(loop.episode_fn(p.robot, p.spec, p.config, p.decimate), in_axes=(None, 0))

    def f(theta, episodes, valid):
        out = run(p.param.to_gains(theta), episodes)
        terms = episode_loss(out.metrics, p.objective, p.spec.diverge_error_m)
        ok = valid & jnp.isfinite(terms.loss)
        return aggregate(jnp.where(ok, terms.loss, 0.0), p.risk, ok), terms

    return f


def heldout_loss(problem: Problem, metrics: EpisodeMetrics) -> tuple[float, LossTerms]:
    """Aggregated loss and per-episode terms of host-side metrics (e.g. ``simulate``'s)."""
    terms = episode_loss(
        jax.tree.map(jnp.asarray, metrics), problem.objective, problem.spec.diverge_error_m
    )
    ok = jnp.isfinite(terms.loss)
    value = aggregate(jnp.where(ok, terms.loss, 0.0), problem.risk, ok)
    return float(value), jax.tree.map(np.asarray, terms)


@program_builder(maxsize=8)
def _compiled_episode_grads(problem: Problem, mode: str):
    return program_jit(episode_grads_fn(problem, mode))


def compiled_episode_grads(problem: Problem, mode: str = "reverse"):
    """The jitted :func:`episode_grads_fn` of ``problem``, one per problem up to its risk
    measure (a mean and a CVaR tuning of the same problem share it)."""
    return _compiled_episode_grads(problem.program_problem(), mode)


@program_builder(maxsize=8)
def compiled_combine(risk: Risk):
    """The jitted :func:`combine` for one risk measure (tiny: a weighted sum over episodes)."""
    return jax.jit(functools.partial(combine, risk=risk))


def make_problem(
    robot: Robot,
    param: Parameterization,
    spec: EpisodeSpec | None = None,
    objective: ObjectiveSpec | None = None,
    config: ControllerConfig | None = None,
    risk: str | Risk = "mean",
) -> Problem:
    return Problem(
        robot=robot,
        param=param,
        spec=DEFAULT_SPEC if spec is None else spec,
        objective=ObjectiveSpec() if objective is None else objective,
        config=ControllerConfig() if config is None else config,
        risk=parse_risk(risk),
    )
