"""``nsi-jax bench grad``: what one tuning gradient costs, in one run.

Prints, each measured in a fresh child process on the default tuning problem (Panda,
``diagonal``, inertia-aware damping, the default scenario):

1. compile of the reverse-mode gradient program, cold (empty cache folder) and warm (the
   serialized program and XLA executable from the cold run): the first call, and that call
   less the second one (one run), which is what tracing or loading and compiling cost;
2. one gradient step against one forward rollout of the same minibatch (``--batch`` ×
   ``--steps``), their ratio, for reverse mode (and forward mode with ``--forward``);
3. the peak resident memory of a ``--mem-batch`` × ``--mem-steps`` gradient (the child's
   ``ru_maxrss``, compile included).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import textwrap
import time

CHILD = textwrap.dedent(
    """
    import json, resource, sys, time, dataclasses
    t0 = time.perf_counter()
    import nsi_jax, jax, jax.numpy as jnp
    from nsi_jax.runtime import cache
    from nsi_jax.runtime.jit import program_jit
    from tuning import objective as ob
    from tuning.params import Parameterization
    from tuning.tuner import Tuner, TuneSettings
    args = json.loads(sys.argv[1])
    cache.enable(args["cache"])
    robot = nsi_jax.load_robot(args["robot"])
    spec = ob.DEFAULT_SPEC.replace(
        timing=dataclasses.replace(ob.DEFAULT_SPEC.timing, duration_s=args["steps"] / 1000)
    )
    prob = ob.make_problem(robot, Parameterization.for_robot(robot), spec)
    settings = TuneSettings(batch=args["batch"], mode=args["mode"])
    tuner = Tuner(prob, settings)
    theta = jax.tree.map(jnp.asarray, prob.param.init_theta(nsi_jax.Gains.default(robot)))
    eps = tuner.minibatch(0)
    valid = tuner.layout.valid()
    t1 = time.perf_counter()
    out = tuner.minibatch_gradient(theta, eps, valid)
    jax.block_until_ready(out)
    t2 = time.perf_counter()
    res = {"import_and_setup_s": t1 - t0, "first_gradient_call_s": t2 - t1,
           "source": tuner.grad_program.last_source}
    jax.block_until_ready(tuner.minibatch_gradient(theta, eps, valid))
    res["second_gradient_call_s"] = time.perf_counter() - t2
    if args["time"]:
        fwd = program_jit(ob.loss_fn(prob))
        jax.block_until_ready(fwd(theta, eps, valid))
        def best(f, k=3):
            ts = []
            for _ in range(k):
                a = time.perf_counter()
                jax.block_until_ready(f())
                ts.append(time.perf_counter() - a)
            return min(ts)
        res["forward_s"] = best(lambda: fwd(theta, eps, valid))
        res["gradient_s"] = best(lambda: tuner.minibatch_gradient(theta, eps, valid))
    res["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print("RESULT " + json.dumps(res))
    """
)


def _child(cache: str, robot: str, batch: int, steps: int, mode: str, time_it: bool) -> dict:
    args = {"cache": cache, "robot": robot, "batch": batch, "steps": steps, "mode": mode}
    args["time"] = time_it
    t0 = time.perf_counter()
    p = subprocess.run(
        [sys.executable, "-c", CHILD, json.dumps(args)], capture_output=True, text=True
    )
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"bench grad: child failed:\n{p.stderr[-3000:]}")
    line = [x for x in p.stdout.splitlines() if x.startswith("RESULT ")][-1]
    out = json.loads(line[len("RESULT ") :])
    out["process_wall_s"] = wall
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="nsi-jax bench grad", description=__doc__.split("\n")[0])
    ap.add_argument("--robot", default="panda")
    ap.add_argument("--batch", type=int, default=256, help="episodes of the timed minibatch")
    ap.add_argument("--steps", type=int, default=500, help="control steps of the timed episodes")
    ap.add_argument("--mem-batch", type=int, default=256)
    ap.add_argument("--mem-steps", type=int, default=1000)
    ap.add_argument("--forward", action="store_true", help="also time forward mode (jacfwd)")
    ap.add_argument("--skip-mem", action="store_true")
    ap.add_argument("--json", default=None, help="write the results here")
    a = ap.parse_args(argv)
    results: dict = {"load_average": os.getloadavg()}
    with tempfile.TemporaryDirectory(prefix="nsi_bench_grad_") as tmp:
        cold = _child(tmp, a.robot, a.batch, a.steps, "reverse", time_it=True)
        warm = _child(tmp, a.robot, a.batch, a.steps, "reverse", time_it=False)
        results["cold"], results["warm"] = cold, warm
        if a.forward:
            results["forward_mode"] = _child(tmp, a.robot, a.batch, a.steps, "forward", True)
        if not a.skip_mem:
            results["memory"] = _child(tmp, a.robot, a.mem_batch, a.mem_steps, "reverse", False)
    ratio = cold["gradient_s"] / cold["forward_s"]
    for r in (cold, warm):  # the first call less a run: what tracing / loading and compiling cost
        r["program_s"] = r["first_gradient_call_s"] - r["second_gradient_call_s"]
    print(f"nsi-jax bench grad: robot={a.robot}, diagonal (26 gains), default scenario")
    print(f"  load average at start: {results['load_average'][0]:.2f}")
    print(
        f"  gradient program, cold: first call {cold['first_gradient_call_s']:.1f} s = trace + "
        f"lower + compile {cold['program_s']:.1f} s (target <= 90 s) + one run "
        f"{cold['second_gradient_call_s']:.2f} s; process {cold['process_wall_s']:.1f} s"
    )
    print(
        f"  gradient program, warm: first call {warm['first_gradient_call_s']:.1f} s = "
        f"{warm['source']} + compile from the cache {warm['program_s']:.1f} s (target <= 10 s) "
        f"+ one run {warm['second_gradient_call_s']:.2f} s; process {warm['process_wall_s']:.1f} s"
    )
    print(
        f"  batch {a.batch} x {a.steps} steps: forward {cold['forward_s']:.2f} s, reverse "
        f"gradient {cold['gradient_s']:.2f} s, ratio {ratio:.1f}x (target <= 5x)"
    )
    if "forward_mode" in results:
        f = results["forward_mode"]
        print(
            f"  forward mode (jacfwd): first call {f['first_gradient_call_s']:.1f} s, "
            f"gradient {f['gradient_s']:.2f} s, {f['gradient_s'] / f['forward_s']:.1f}x"
        )
    if "memory" in results:
        m = results["memory"]
        print(
            f"  peak RSS of a {a.mem_batch} x {a.mem_steps}-step gradient process: "
            f"{m['peak_rss_mb'] / 1024:.2f} GB (target <= 4 GB)"
        )
    if a.json:
        with open(a.json, "w") as f:
            json.dump(results, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
