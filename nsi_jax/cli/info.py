"""``nsi-jax info``: versions, devices, XLA flag state, built-in robots."""

from __future__ import annotations

import argparse
import sys


def add(sub) -> None:
    s = sub.add_parser("info", help="versions, devices, XLA flag state, built-in robots")
    s.set_defaults(func=run)


def run(_args: argparse.Namespace) -> int:
    import jax
    import jaxlib
    import mujoco
    import numpy as np

    import nsi_jax
    from nsi_jax.runtime import _xla

    state = nsi_jax.flag_state()
    print(f"nsi_jax     {nsi_jax.__version__}")
    print(f"python      {sys.version.split()[0]}")
    print(f"jax         {jax.__version__} (jaxlib {jaxlib.__version__})")
    print(f"mujoco      {mujoco.__version__} (mjx {mujoco.__version__})")
    print(f"numpy       {np.__version__}")
    print(f"devices     {', '.join(str(d) for d in jax.devices())}")
    print(f"CPU devices {jax.local_device_count('cpu')} ({_xla.devices_state()['source']})")
    flag = "in effect" if state["in_effect"] else "NOT in effect"
    print(f"XLA flag    --xla_cpu_use_fusion_emitters=false {flag} ({state['action']})")
    print(f"XLA_FLAGS   {state['XLA_FLAGS'] or '(empty)'}")
    print("robots:")
    for name in nsi_jax.builtin_robots():
        r = nsi_jax.load_robot(name)
        desc = r.metadata.get("description", "")
        print(f"  {name:<10} n={r.n} r={r.r} ee_site={r.ee_site!r}  {desc}")
    return 0
