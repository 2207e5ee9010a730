"""The batched episode engine: thousands of vmapped disturbance episodes, in chunks, sharded.

``simulate(robot, gains, spec, key, n_episodes)`` samples the episodes (deterministic per
episode index), runs them in fixed-size chunks of ``jit(vmap(episode))`` (one compile; the last
chunk is padded), shards each chunk's episode axis over ``jax.devices()`` with a
``NamedSharding``, and returns per-episode metrics plus a decimated error envelope. Nothing
per step is kept but that envelope, so memory is bounded by the chunk size.

What the controller sees vs the plant: the plant carries the sampled payload, damping and
friction; the controller uses the nominal gravity model (the payload is unknown to it), reads
M and J at the true state, and gets measurements delayed and noisy as specified (noise enters
to first order: p_meas = p + J_p δq, R_meas = exp([J_ω δq]×) R, q̇_meas = q̇ + δq̇).

The parts: the scenario's meaning in :mod:`nsi_jax.simulation.scenario`, one episode's
closed loop in :mod:`nsi_jax.simulation.loop`, the device layout in
:mod:`nsi_jax.simulation.layout`; this module compiles and caches the batch programs and runs
them chunk by chunk.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from pathlib import Path
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import ConfigError
from ..law.controller import ControllerConfig
from ..law.gains import Gains
from ..plant.robot import Robot
from ..runtime import cache, distributed
from ..runtime.digests import robot_digest
from ..runtime.jit import program_builder, program_jit
from ..runtime.program_cache import CachedProgram
from . import loop, metrics
from .episodes import (
    Episodes,
    EpisodeSpec,
    default_push_bodies,
    program_spec,
    push_body_ids,
    sampler,
)
from .layout import EpisodeLayout, replicate


@dataclasses.dataclass(frozen=True)
class SimResult:
    """Host-side (numpy) results of :func:`simulate`."""

    metrics: metrics.EpisodeMetrics
    envelope: np.ndarray  # (episodes, T_dec, 2)
    envelope_dt_s: float
    episodes: Episodes
    push_body_names: tuple[str, ...]
    spec: EpisodeSpec


@program_builder(maxsize=16)
def compiled_batch(robot: Robot, spec: EpisodeSpec, config: ControllerConfig, decimate: int):
    """``jit(vmap(episode))`` taking (gains, episodes); cached per static configuration."""
    return program_jit(jax.vmap(loop.episode_fn(robot, spec, config, decimate), in_axes=(None, 0)))


def batch_program(
    robot: Robot,
    spec: EpisodeSpec,
    config: ControllerConfig,
    decimate: int,
    directory: Path | None,
) -> CachedProgram:
    """:func:`compiled_batch` run through the serialized-program cache in ``directory``
    (None: traced in this process), one per :func:`~.episodes.program_spec` of ``spec``:
    specs that differ only in the sampled ranges share it."""
    return _batch_program(robot, program_spec(spec), config, decimate, directory)


@program_builder(maxsize=16)
def _batch_program(robot, spec, config, decimate, directory) -> CachedProgram:
    key_parts = {
        "robot": robot_digest(robot),
        "spec": spec.to_dict(),
        "config": dataclasses.asdict(config),
        "decimate": decimate,
    }
    fn = compiled_batch(robot, spec, config, decimate)
    return CachedProgram(fn, f"episodes-{robot.name}", key_parts, directory)


@program_builder(maxsize=16)
def sample_program(robot: Robot, spec: EpisodeSpec, directory: Path | None) -> CachedProgram:
    """The episode sampler ``(key, indices) -> Episodes`` through the program cache."""
    key_parts = {"robot": robot_digest(robot), "spec": spec.to_dict()}
    return CachedProgram(sampler(spec, robot), f"sample-{robot.name}", key_parts, directory)


def simulate(
    robot: Robot,
    gains: Gains,
    spec: EpisodeSpec,
    key: jax.Array,
    n_episodes: int,
    config: ControllerConfig = ControllerConfig(),
    chunk_size: int = 256,
    decimate: int = 10,
    devices=None,
    progress: Callable[[int, int], None] | None = None,
    program_dir: Path | str | Literal["auto"] | None = "auto",
) -> SimResult:
    """Run ``n_episodes`` sampled episodes and return host-side metrics and envelopes.

    Args:
      robot, gains, spec: what to simulate. key: PRNG key of the episode sample.
      n_episodes: ≥ 1. config: controller options (the spec's sensing section overrides
        saturation and rate limit). chunk_size: episodes per compiled call (memory bound);
        rounded up to a multiple of the device count. decimate: envelope sample period [steps].
      devices: devices to shard over (default all: with several processes
        (:mod:`nsi_jax.runtime.distributed`), every process's; each process then samples the
        episodes
        of its own devices and gets every episode's results back). progress: callback(done,
        total).
      program_dir: folder of serialized programs (:mod:`nsi_jax.runtime.program_cache`); "auto" uses
        the one :func:`nsi_jax.runtime.cache.enable` turned on (none by default); None traces here.
    """
    if n_episodes < 1:
        raise ConfigError(f"episodes: must be >= 1, got {n_episodes}")
    if chunk_size < 1 or decimate < 1:
        raise ConfigError("chunk_size and decimate must be >= 1")
    push_body_ids(robot, spec)  # unknown body names fail here, before any compile
    layout = EpisodeLayout.over_devices(min(chunk_size, n_episodes), devices)
    if program_dir == "auto":
        program_dir = cache.program_dir()
    program_dir = None if program_dir is None else Path(program_dir)
    fn = batch_program(robot, spec, config, decimate, program_dir)
    sample_chunk = sample_program(robot, spec, program_dir)
    # replicated: gains from a file and the tuner's replicated θ run the same program
    gains = replicate(gains, layout.mesh)
    # several processes: each loads (or traces) and compiles the programs at its own pace,
    # then they run together (nsi_jax.runtime.distributed.run_together)
    run_chunk = _run_chunk_together if jax.process_count() > 1 else _run_chunk
    outs, eps_all = [], []
    chunk = layout.padded
    for start in range(0, n_episodes, chunk):
        count = min(chunk, n_episodes - start)  # padded chunk: the extra episodes are dropped
        out, eps = run_chunk(layout, fn, sample_chunk, gains, key, start, count, n_episodes)
        outs.append(out)
        eps_all.append(eps)
        if progress is not None:
            progress(start + count, n_episodes)
    cat = lambda *xs: np.concatenate(xs, axis=0)  # noqa: E731
    out = jax.tree.map(cat, *outs)
    body_names = spec.pushes.bodies or default_push_bodies(robot)
    return SimResult(
        metrics=out.metrics,
        envelope=out.envelope,
        envelope_dt_s=decimate * spec.timing.control_dt_s,
        episodes=jax.tree.map(cat, *eps_all),
        push_body_names=tuple(body_names),
        spec=spec,
    )


def _run_chunk(layout: EpisodeLayout, fn, sample_chunk, gains, key, start, count, total):
    """(outputs, episodes) of the chunk from episode ``start``, on host, its first ``count``."""
    eps = layout.sample(sample_chunk, key, start)
    out = fn(gains, eps)
    out = jax.tree.map(lambda x: np.asarray(x)[:count], out)
    eps = jax.tree.map(
        lambda x: (
            np.asarray(jax.random.key_data(x))[:count]
            if jnp.issubdtype(x.dtype, jax.dtypes.prng_key)
            else np.asarray(x)[:count]
        ),
        eps,
    )
    return out, eps


def _run_chunk_together(layout: EpisodeLayout, fn, sample_chunk, gains, key, start, count, total):
    """:func:`_run_chunk` with several processes: global arrays, each process samples the
    episodes of its own devices and gets every episode's results back."""
    chunk = layout.padded
    distributed.doing(f"simulate chunk {start // chunk + 1}/{-(-total // chunk)}")
    eps = distributed.shard_from_local(
        lambda a, b: sample_chunk(key, jnp.arange(start + a, start + b)), chunk, layout.sharding
    )
    out = distributed.run_together(fn, gains, eps)
    out, eps_host = distributed.gather((out, eps), layout.mesh)
    cut = functools.partial(jax.tree.map, lambda x: x[:count])
    return cut(out), cut(eps_host)
