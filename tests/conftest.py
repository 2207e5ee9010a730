"""Shared fixtures. Precision tests run inside ``jax.enable_x64(True)``; the rest is float32.

Compiled functions are shared through session fixtures; JAX's persistent compilation cache lives
in ``.jax_cache/`` (git-ignored) so a second run of the suite compiles far less.
"""

from __future__ import annotations

import os
from pathlib import Path

# One CPU device per test process (set before nsi_jax is imported, which would otherwise ask
# for one per core): pytest-xdist already runs one worker per core, and the suite's
# subprocesses load the programs these workers compile (same device count, same keys). The
# tests of the one-device-per-core default and of several devices set their own count.
os.environ.setdefault("NSI_JAX_CPU_DEVICES", "1")

import jax
import mujoco
import numpy as np
import pytest

import nsi_jax

ROOT = Path(__file__).resolve().parent.parent
FIXTURES = Path(__file__).resolve().parent / "assets"

# The suite's XLA executables go where nsi_jax.runtime.cache puts them for
# NSI_JAX_CACHE_DIR=CACHE_ROOT
# (the subprocess tests and the notebook kernels): a program compiled in this process is then
# loaded, not compiled again, by every command-line test and notebook that runs it.
CACHE_ROOT = Path(os.environ.get("NSI_JAX_TEST_CACHE", str(ROOT / ".jax_cache")))
jax.config.update("jax_compilation_cache_dir", str(CACHE_ROOT / "xla"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

HEAVY_ENV = "NSI_JAX_HEAVY_TESTS"


def pytest_collection_modifyitems(config, items):
    """Tests marked ``heavy`` (executing the notebooks, starting several processes: minutes
    each, mostly compiling) are skipped unless $NSI_JAX_HEAVY_TESTS=1, so that `pytest -q`
    stays inside its 20-minute budget on 2 cores; .ci/run runs them in a second step."""
    if os.environ.get(HEAVY_ENV) == "1":
        return
    skip = pytest.mark.skip(reason=f"heavy: set {HEAVY_ENV}=1 to run (.ci/run does)")
    for item in items:
        if "heavy" in item.keywords:
            item.add_marker(skip)


# Every robot the general code paths must handle: built-ins plus r = 0 and r = 2 fixtures.
ROBOT_IDS = ["panda", "iiwa14", "arm6", "panda_rail"]


def robot_source(robot_id: str) -> str:
    """Name or path that ``load_robot`` takes for a robot id of ``ROBOT_IDS``."""
    if robot_id in ("arm6", "panda_rail"):
        return str(FIXTURES / robot_id)
    return robot_id


_ROBOTS: dict[tuple[str, str], nsi_jax.Robot] = {}


def get_robot(robot_id: str, dtype: str = "float32") -> nsi_jax.Robot:
    """Session-wide cache of loaded robots (float64 ones must be used under x64)."""
    key = (robot_id, dtype)
    if key not in _ROBOTS:
        base = _ROBOTS.get((robot_id, "float32"))
        if base is None:
            # outside x64 even when first asked for inside it (a float64 test): loaded under x64
            # the float32 robot would carry int64 index arrays (another digest, other programs)
            with jax.enable_x64(False):
                base = nsi_jax.load_robot(robot_source(robot_id))
        _ROBOTS[(robot_id, "float32")] = base
        if dtype == "float64":
            with jax.enable_x64(True):
                _ROBOTS[key] = base.astype("float64")
    return _ROBOTS[key]


def random_states(robot: nsi_jax.Robot, count: int, seed: int = 0):
    """(count, n) joint positions inside the limits and velocities up to 1 rad/s, float64."""
    rng = np.random.default_rng(seed)
    lo, hi = robot.q_limits[:, 0], robot.q_limits[:, 1]
    lo = np.where(np.isfinite(lo), lo, -np.pi)
    hi = np.where(np.isfinite(hi), hi, np.pi)
    q = rng.uniform(lo + 0.05 * (hi - lo), hi - 0.05 * (hi - lo), size=(count, robot.n))
    qd = rng.uniform(-1.0, 1.0, size=(count, robot.n))
    return q, qd


def mj_J_M(robot: nsi_jax.Robot, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flange Jacobian (6, n) and M (n, n) at q from MuJoCo's C API (float64)."""
    m = robot.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = q
    mujoco.mj_forward(m, d)
    M = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, M)
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jp, jr, robot.ee_site_id)
    return np.vstack([jp, jr]), M


@pytest.fixture(scope="session")
def panda() -> nsi_jax.Robot:
    return get_robot("panda")


@pytest.fixture
def key() -> jax.Array:
    return jax.random.key(0)


# -- tuning at test size (shared by test_tuning and test_check: same programs, compiled once) --


def short_tuning_spec():
    """The default tuning scenario (delay, noise, rate limit, payload) on a 0.1 s horizon, with
    the push early so that 100 steps see it."""
    import dataclasses

    from tuning import objective as ob

    d = ob.DEFAULT_SPEC
    return d.replace(
        timing=dataclasses.replace(d.timing, duration_s=0.1),
        pushes=dataclasses.replace(
            d.pushes, force_N=(20.0, 60.0), onset_s=(0.0, 0.03), duration_s=(0.02, 0.05)
        ),
    )


def short_tuning_settings():
    from tuning.tuner import TuneSettings

    return TuneSettings(steps=4, batch=4, heldout=4, eval_every=2, learning_rate=0.3)


@pytest.fixture(scope="module")
def program_caches():
    """Serialized programs in CACHE_ROOT/programs as well (shared with subprocess tests); the
    XLA executables stay in CACHE_ROOT/xla, where the whole suite keeps them."""
    from nsi_jax.runtime import cache

    cache.enable(CACHE_ROOT)
    yield CACHE_ROOT
    suite_xla_cache()


def suite_xla_cache() -> None:
    """Back to the suite's setting: XLA executables in CACHE_ROOT/xla, no serialized programs."""
    from nsi_jax.runtime import cache

    cache.enable(CACHE_ROOT, programs=False)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
