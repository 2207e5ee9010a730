"""Shared fixtures. Precision tests run inside ``jax.enable_x64(True)``; the rest is float32.

Compiled functions are shared through session fixtures; JAX's persistent compilation cache lives
in ``.jax_cache/`` (git-ignored) so a second run of the suite compiles far less.
"""

from __future__ import annotations

import ctypes
import gc
import os
import resource
import time
from pathlib import Path

# One CPU device per test process (set before nsi_jax is imported, which would otherwise ask
# for one per core): pytest-xdist already runs one worker per core, and the suite's
# subprocesses load the programs these workers compile (same device count, same keys). The
# tests of the one-device-per-core default and of several devices set their own count.
os.environ.setdefault("NSI_JAX_CPU_DEVICES", "1")

# The suite compiles several hundred programs and runs each for a few hundred steps at most:
# compile time is nearly all of its CPU time, and most of a large program's compile is LLVM
# optimising the generated code. At LLVM level 0 (XLA's HLO passes, fusion included, still run
# as shipped) test_engine.py took 56 s of CPU instead of 97 s (same machine, cold caches). The
# numbers tested are the same programs' up to float32 rounding; the command-line subprocesses
# and notebook kernels inherit the flag, so what they load from the suite's caches matches.
# NSI_JAX_TEST_XLA_OPT=default runs the suite at XLA's default level instead.
os.environ["XLA_FLAGS"] = (
    os.environ.get("XLA_FLAGS", "")
    if os.environ.get("NSI_JAX_TEST_XLA_OPT") == "default"
    or "--xla_backend_optimization_level" in os.environ.get("XLA_FLAGS", "")  # set: kept
    else f"{os.environ.get('XLA_FLAGS', '')} --xla_backend_optimization_level=0".strip()
)

import jax
import mujoco
import numpy as np
import pytest

import nsi_jax

ROOT = Path(__file__).resolve().parent.parent

#: the suite's own XLA flag (above), for subprocesses that set XLA_FLAGS themselves
TEST_XLA_FLAGS = " ".join(
    f for f in os.environ["XLA_FLAGS"].split() if f.startswith("--xla_backend_optimization")
)
FIXTURES = Path(__file__).resolve().parent / "assets"

# The suite's XLA executables go where nsi_jax.runtime.cache puts them for
# NSI_JAX_CACHE_DIR=CACHE_ROOT (the subprocess tests and the notebook kernels): a program
# compiled in this process is then loaded, not compiled again, by every command-line test and
# notebook that runs it.
CACHE_ROOT = Path(os.environ.get("NSI_JAX_TEST_CACHE", str(ROOT / ".jax_cache")))
# nsi_jax's own cache root for everything the suite runs (in-process command lines, their
# subprocesses, notebook kernels): the suite's folder, never the user's ~/.cache/nsi_jax
os.environ.setdefault("NSI_JAX_CACHE_DIR", str(CACHE_ROOT))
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


RSS_LOG_ENV = "NSI_JAX_TEST_RSS_LOG"  # a file: one line per test file (worker, RSS, peak, time)


def _cpu_s() -> float:
    """User + system CPU seconds of this process and its finished children."""
    usage = [resource.getrusage(w) for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)]
    return sum(u.ru_utime + u.ru_stime for u in usage)


def _rss_kib() -> tuple[int, int]:
    """(resident, peak resident) of this process in KiB, from /proc (0, 0 where there is none)."""
    try:
        fields = dict(
            line.split(":", 1) for line in Path("/proc/self/status").read_text().splitlines()
        )
        return int(fields["VmRSS"].split()[0]), int(fields["VmHWM"].split()[0])
    except (OSError, KeyError, ValueError):
        return 0, 0


def _return_freed_memory() -> None:
    """glibc keeps freed heap pages; give them back so the resident size falls (no-op elsewhere)."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


@pytest.fixture(scope="module", autouse=True)
def _release_programs_after_each_file(request):
    """After each test file, drop the compiled programs it held (release_programs) and give the
    memory back: with --dist loadfile a worker runs whole files, and a program another file
    needs again loads from the suite's persistent XLA cache (CACHE_ROOT/xla) in about a second
    instead of staying resident for the rest of the session. Without this a worker grows to
    about 6-8 GB; $NSI_JAX_TEST_RSS_LOG=FILE logs each file's resident size before and after,
    its wall time and its CPU time (this worker and the subprocesses it waited for)."""
    wall0, cpu0 = time.perf_counter(), _cpu_s()
    yield
    from nsi_jax.runtime.jit import release_programs

    before = _rss_kib()
    release_programs()
    gc.collect()
    _return_freed_memory()
    log = os.environ.get(RSS_LOG_ENV)
    if log:
        after = _rss_kib()
        worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
        with open(log, "a") as f:
            f.write(
                f"{time.time():.0f}\t{worker}\t{Path(request.node.path).name}\t"
                f"rss_before_MiB={before[0] // 1024}\trss_after_MiB={after[0] // 1024}\t"
                f"peak_MiB={after[1] // 1024}\twall_s={time.perf_counter() - wall0:.1f}\t"
                f"cpu_s={_cpu_s() - cpu0:.1f}\n"
            )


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
