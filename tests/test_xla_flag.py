"""The fast-CPU XLA flags (fusion emitters off, one CPU device per core) and the silenced warp
messages, each checked in a fresh interpreter."""

from __future__ import annotations

import os
import subprocess
import sys

FLAG = "--xla_cpu_use_fusion_emitters=false"

# Times jit(vmap(mjx.kinematics)) on the Panda at batch 64 and prints ms per call.
_TIMING = r"""
import time, numpy as np, jax, jax.numpy as jnp
import nsi_jax
from nsi_jax.plant._mjx import mjx
r = nsi_jax.load_robot("panda")
q = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (64, r.n)), jnp.float32)
f = jax.jit(jax.vmap(lambda q: mjx.kinematics(r.mjx_model, r.data_template.replace(qpos=q)).xpos))
f(q).block_until_ready()
t = time.perf_counter(); n = 5
for _ in range(n): f(q).block_until_ready()
print("MS", (time.perf_counter() - t) / n * 1e3)
print("FLAGS", nsi_jax.flag_state()["in_effect"])
"""


def _run(
    code: str, xla_flags: str | None, devices: str | None = "1"
) -> subprocess.CompletedProcess:
    """``code`` in a fresh interpreter with ``XLA_FLAGS`` and ``$NSI_JAX_CPU_DEVICES`` as given
    (None: unset)."""
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "NSI_JAX_CPU_DEVICES")}
    if xla_flags is not None:
        env["XLA_FLAGS"] = xla_flags
    if devices is not None:
        env["NSI_JAX_CPU_DEVICES"] = devices
    env["JAX_PLATFORMS"] = "cpu"
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    return subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600
    )


def test_import_adds_flag():
    p = _run("import os, nsi_jax; print(os.environ['XLA_FLAGS'])", None)
    assert p.returncode == 0, p.stderr
    assert FLAG in p.stdout.split()


def test_user_flag_value_is_kept():
    p = _run(
        "import os, nsi_jax; print(os.environ['XLA_FLAGS']); print(nsi_jax.flag_state()['action'])",
        "--xla_cpu_use_fusion_emitters=true --xla_force_host_platform_device_count=1",
    )
    assert p.returncode == 0, p.stderr
    assert "--xla_cpu_use_fusion_emitters=true" in p.stdout
    assert FLAG not in p.stdout
    assert "user-set" in p.stdout


def test_warns_when_jax_initialized_first():
    code = (
        "import warnings, jax.numpy as jnp; jnp.zeros(1)\n"
        "with warnings.catch_warnings(record=True) as w:\n"
        "    warnings.simplefilter('always')\n"
        "    import nsi_jax\n"
        "print([type(x.message).__name__ for x in w]); print(nsi_jax.flag_state()['action'])\n"
    )
    p = _run(code, None)
    assert p.returncode == 0, p.stderr
    assert "XlaFlagWarning" in p.stdout and "too-late" in p.stdout


def test_no_warp_lines_reach_users():
    p = _run("import nsi_jax; from nsi_jax.plant._mjx import mjx; import mujoco.mjx", None)
    assert p.returncode == 0, p.stderr
    assert "warp" not in p.stdout.lower() and "warp" not in p.stderr.lower()


def test_flag_is_in_effect():
    """The flag changes MJX speed by ~500x (measured: 842 ms vs 1.5 ms per call).

    Proof that it is in effect: the same kernel with the flag forced off by the user is at
    least 10x slower than with nsi_jax's default. The margin (10x against a measured ~500x)
    makes machine noise irrelevant.
    """
    fast = _run(_TIMING, None)
    slow = _run(_TIMING, "--xla_cpu_use_fusion_emitters=true")
    assert fast.returncode == 0 and slow.returncode == 0, fast.stderr + slow.stderr

    def ms(p):
        return float(next(ln.split()[1] for ln in p.stdout.splitlines() if ln.startswith("MS")))

    assert "FLAGS True" in fast.stdout and "FLAGS False" in slow.stdout
    assert ms(slow) > 10 * ms(fast), (ms(slow), ms(fast))


_DEVICES = (
    "import os, warnings\n"
    "with warnings.catch_warnings(record=True) as w:\n"
    "    warnings.simplefilter('always')\n"
    "    import nsi_jax\n"
    "import jax\n"
    "from nsi_jax.runtime import _xla\n"
    "print('DEVICES', len(jax.devices()), 'CORES', len(os.sched_getaffinity(0)))\n"
    "print('ACTION', _xla.devices_state()['action'])\n"
    "print('WARNINGS', [str(x.message) for x in w])\n"
)


def _devices(p: subprocess.CompletedProcess) -> tuple[int, int, str, str]:
    assert p.returncode == 0, p.stderr
    lines = {ln.split()[0]: ln.split(None, 1)[1] for ln in p.stdout.splitlines() if ln.strip()}
    n, _, cores = lines["DEVICES"].split()
    return int(n), int(cores), lines["ACTION"], lines["WARNINGS"]


def test_one_cpu_device_per_usable_core_by_default():
    n, cores, action, warned = _devices(_run(_DEVICES, None, devices=None))
    assert n == cores, (n, cores)
    assert action == ("added" if cores > 1 else "one") and warned == "[]"


def test_cpu_device_count_from_the_environment_or_xla_flags():
    n, _, action, _ = _devices(_run(_DEVICES, None, devices="3"))
    assert (n, action) == (3, "added")
    n, _, action, _ = _devices(_run(_DEVICES, None, devices="1"))
    assert (n, action) == (1, "one")
    # a count the user put in XLA_FLAGS wins over both
    n, _, action, _ = _devices(
        _run(_DEVICES, "--xla_force_host_platform_device_count=3", devices="1")
    )
    assert (n, action) == (3, "user-set")


def test_bad_cpu_device_count_warns_and_uses_the_cores():
    n, cores, _, warned = _devices(_run(_DEVICES, None, devices="zero"))
    assert n == cores
    assert "NSI_JAX_CPU_DEVICES='zero' is not a positive integer" in warned, warned
