"""The serialized-program cache (jax.export): keys, corrupt entries, bit-identical results.

Most checks use a small toy program (cheap to trace and compile); one test runs the real
episode program of the engine through the cache and compares it with the traced one.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
import subprocess
import sys
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import suite_xla_cache

import nsi_jax
from nsi_jax.runtime import cache, digests, prefetch, program_cache, program_file, tree_data
from nsi_jax.runtime.program_cache import CachedProgram, ProgramCacheWarning
from nsi_jax.simulation import engine, loop
from nsi_jax.simulation.episodes import EpisodeSpec


@tree_data.register_tree_class
class Out(NamedTuple):
    y: jax.Array
    key: jax.Array


def _toy(params, key):
    noise = jax.random.normal(key, params["w"].shape)
    return Out(y=jnp.tanh(params["w"] * 3.0 + noise), key=jax.random.split(key)[0])


TOY = jax.jit(_toy)


def _args():
    return ({"w": jnp.linspace(-1.0, 1.0, 5, dtype=jnp.float32)}, jax.random.key(3))


def _leaves_equal(a, b) -> bool:
    def data(x):
        if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
            x = jax.random.key_data(x)
        return np.asarray(x)

    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(
        np.array_equal(data(x), data(y)) for x, y in zip(la, lb, strict=True)
    )


def test_export_then_load_is_bit_identical(tmp_path):
    args = _args()
    first = CachedProgram(TOY, "toy", {"v": 1}, tmp_path)
    out1 = first(*args)
    assert first.last_source == "exported"
    assert len(list(tmp_path.glob("toy-*.nsiprog"))) == 1
    second = CachedProgram(TOY, "toy", {"v": 1}, tmp_path)  # a new process, in effect
    out2 = second(*args)
    assert second.last_source == "loaded"
    plain = TOY(*args)
    assert isinstance(out2, Out) and jnp.issubdtype(out2.key.dtype, jax.dtypes.prng_key)
    assert _leaves_equal(out1, plain) and _leaves_equal(out2, plain)
    # no folder: the function itself
    none = CachedProgram(TOY, "toy", {"v": 1}, None)
    assert _leaves_equal(none(*args), plain) and none.last_source == "traced"


def test_trace_ahead_writes_the_entry_and_the_call_only_compiles_it(tmp_path):
    """trace_ahead traces and writes the program without compiling it; the first call then
    compiles that trace (no second trace) and gives what the function gives. Where there is
    nothing to trace (an entry in the folder, or no folder) it does nothing."""
    traces = []

    def counted(params, key):
        traces.append(1)  # runs once per trace
        return _toy(params, key)

    args = _args()
    prog = CachedProgram(jax.jit(counted), "toy", {"v": "ahead"}, tmp_path)
    prog.trace_ahead(*args)
    assert len(traces) == 1 and not prog._compiled
    assert len(list(tmp_path.glob("toy-*.nsiprog"))) == 1
    prog.trace_ahead(*args)  # traced already: nothing more
    out = prog(*args)
    assert len(traces) == 1 and prog.last_source == "exported"
    assert _leaves_equal(out, TOY(*args))
    other = CachedProgram(jax.jit(counted), "toy", {"v": "ahead"}, tmp_path)
    other.trace_ahead(*args)  # its entry is in the folder: loaded by the call, not traced
    assert len(traces) == 1 and not other._traced
    assert _leaves_equal(other(*args), out) and other.last_source == "loaded"
    none = CachedProgram(jax.jit(counted), "toy", {"v": "ahead"}, None)
    none.trace_ahead(*args)
    assert len(traces) == 1


def test_a_program_is_freed_with_its_last_reference(tmp_path):
    """A CachedProgram that ran (loaded, or traced and written) holds no reference cycle: its
    compiled executable goes as soon as its last user drops it, not at the garbage collector's
    next pass (a tuner's gradient program is about 0.5 GB resident)."""
    import gc
    import weakref

    args = _args()
    gc.collect()
    gc.disable()
    try:
        for _ in ("exported", "loaded"):
            prog = CachedProgram(TOY, "toy", {"v": 1}, tmp_path)
            prog(*args)
            gone = weakref.ref(prog)
            del prog
            assert gone() is None
    finally:
        gc.enable()


def test_two_threads_asking_at_once_load_the_program_once(tmp_path, monkeypatch):
    """Two threads that call the same CachedProgram at once (a tuner's first step in the
    background and a second tuner of the same problem) get one loaded program: the second
    waits for the first's load instead of loading (or tracing and writing) a copy of its own,
    which doubled the resident size of a gradient program. The first load is slowed (0.5 s)
    so that the two calls overlap."""
    import threading
    import time

    args = _args()
    CachedProgram(TOY, "toy", {"v": 1}, tmp_path)(*args)  # an entry to load
    prog = CachedProgram(TOY, "toy", {"v": 1}, tmp_path)
    real, loads = prog._load_or_export, []

    def slow_load(*a):
        loads.append(threading.current_thread().name)
        time.sleep(0.5)
        return real(*a)

    monkeypatch.setattr(prog, "_load_or_export", slow_load)
    outs = {}
    threads = [
        threading.Thread(target=lambda n=n: outs.update({n: prog(*args)}), name=f"t{n}")
        for n in range(2)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(loads) == 1, loads
    assert _leaves_equal(outs[0], outs[1]) and _leaves_equal(outs[0], TOY(*args))


def test_every_key_ingredient_retraces(tmp_path, monkeypatch):
    """Changing any ingredient gives a new key, so a new trace and a new file."""
    args = _args()
    base = CachedProgram(TOY, "toy", {"v": 1}, tmp_path)
    base(*args)
    seen = {base.digest(base.ingredients(args))}

    def fresh_digest(prog, call_args):
        d = prog.digest(prog.ingredients(call_args))
        prog(*call_args)
        assert prog.last_source == "exported", "a changed ingredient must retrace"
        assert d not in seen
        seen.add(d)

    # the caller's part (robot digest, spec, config, chunk, ... are passed in here)
    fresh_digest(CachedProgram(TOY, "toy", {"v": 2}, tmp_path), args)
    # input shape (chunk size), dtype, pytree structure
    fresh_digest(
        CachedProgram(TOY, "toy", {"v": 1}, tmp_path),
        ({"w": jnp.zeros(6, jnp.float32)}, args[1]),
    )
    fresh_digest(
        CachedProgram(TOY, "toy", {"v": 1}, tmp_path),
        ({"w": jnp.zeros(5, jnp.int32)}, args[1]),
    )
    fresh_digest(
        CachedProgram(TOY, "toy", {"v": 1}, tmp_path),
        ({"w": jnp.zeros(5), "extra": jnp.zeros(())}, args[1]),
    )
    # environment: versions, package version and source, device count, x64
    env0 = program_cache.environment()
    for field, value in (
        ("jax", "0.0.0"),
        ("jaxlib", "0.0.0"),
        ("mujoco", "0.0.0"),
        ("mujoco_mjx", "0.0.0"),
        ("nsi_jax", "9.9.9"),
        ("nsi_jax_source", "edited"),
        ("device_count", env0["device_count"] + 1),
        ("x64", not env0["x64"]),
    ):
        changed = dict(env0, **{field: value})
        monkeypatch.setattr(program_cache, "environment", lambda c=changed: c)
        fresh_digest(CachedProgram(TOY, "toy", {"v": 1}, tmp_path), args)
    monkeypatch.undo()
    again = CachedProgram(TOY, "toy", {"v": 1}, tmp_path)
    again(*args)
    assert again.last_source == "loaded"


@pytest.mark.parametrize("damage", ["truncate", "flip", "garbage", "empty"])
def test_corrupt_entry_is_rebuilt_with_a_warning(tmp_path, damage):
    args = _args()
    CachedProgram(TOY, "toy", {"v": 1}, tmp_path)(*args)
    (path,) = tmp_path.glob("toy-*.nsiprog")
    raw = path.read_bytes()
    if damage == "truncate":
        path.write_bytes(raw[: len(raw) // 2])
    elif damage == "flip":
        path.write_bytes(raw[:-10] + bytes(b ^ 0xFF for b in raw[-10:]))
    elif damage == "garbage":
        path.write_bytes(b"not a program")
    else:
        path.write_bytes(b"")
    prog = CachedProgram(TOY, "toy", {"v": 1}, tmp_path)
    with pytest.warns(ProgramCacheWarning, match="rebuilding"):
        out = prog(*args)
    assert prog.last_source == "exported"
    assert _leaves_equal(out, TOY(*args))
    with warnings.catch_warnings():
        warnings.simplefilter("error", ProgramCacheWarning)
        again = CachedProgram(TOY, "toy", {"v": 1}, tmp_path)
        again(*args)
    assert again.last_source == "loaded"


class _OpensAMarker:
    """A pickle that, when loaded, creates the file ``path`` (any code would run the same way)."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def _replace_body(path, body: bytes) -> None:
    """Give the entry at ``path`` a new body, with a header that matches it (as anyone who can
    write the folder could): checksum and length recomputed, everything else kept."""
    raw = path.read_bytes()
    magic = raw[: raw.index(b"\n") + 1]
    n = int.from_bytes(raw[len(magic) : len(magic) + 8], "little")
    header = json.loads(raw[len(magic) + 8 : len(magic) + 8 + n])
    header.update(body_bytes=len(body), body_sha256=program_cache.hashlib.sha256(body).hexdigest())
    text = json.dumps(header).encode()
    path.write_bytes(magic + len(text).to_bytes(8, "little") + text + body)


def _edit_header(path, edit) -> None:
    raw = path.read_bytes()
    m = len(program_file.MAGIC)
    n = int.from_bytes(raw[m : m + 8], "little")
    header = json.loads(raw[m + 8 : m + 8 + n])
    edit(header)
    text = json.dumps(header).encode()
    path.write_bytes(raw[:m] + len(text).to_bytes(8, "little") + text + raw[m + 8 + n :])


def test_an_entry_that_would_run_code_is_not_run(tmp_path):
    """An entry whose body is a pickle that runs code when loaded, with a header that matches
    it: nothing of it runs (no marker file), the call warns once, rebuilds the program and
    gives the traced result. (Entries were pickles before: this opened the marker.)"""
    args = _args()
    CachedProgram(TOY, "toy", {"v": 1}, tmp_path)(*args)
    (path,) = tmp_path.glob("toy-*.nsiprog")
    marker = tmp_path / "marker"
    _replace_body(path, pickle.dumps({"serialized": _OpensAMarker(marker)}))
    prog = CachedProgram(TOY, "toy", {"v": 1}, tmp_path)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = prog(*args)
    assert not marker.exists()
    rebuilt = [w for w in caught if issubclass(w.category, ProgramCacheWarning)]
    assert len(rebuilt) == 1 and "rebuilding" in str(rebuilt[0].message), caught
    assert prog.last_source == "exported" and _leaves_equal(out, TOY(*args))
    _replace_body(path, pickle.dumps({"serialized": _OpensAMarker(marker)}))
    del prog  # (while a program holds the entry loaded, it is not prefetched)
    prefetch.prefetch([path])  # the background reader does not run it either
    prefetch.join_prefetch_threads()
    assert not marker.exists()
    assert prefetch._PREFETCHED.pop(path).exception() is not None  # refused there too


@pytest.mark.parametrize(
    "edit",
    [
        "unknown_class",
        "os_class",
        "tree_shape",
        "dict_keys",
        "key_kind",
        "key_kind_name",
        "key_on_float",
        "output_count",
        "placement",
        "no_program",
    ],
)
def test_a_tampered_header_is_rebuilt_with_a_warning(tmp_path, edit):
    """A header edited by hand (or by someone else) with a valid checksum: an output tree
    naming a class that is not registered (not imported either), one that does not fit its
    outputs, malformed key kinds or placement, a missing program record: one warning, rebuilt,
    the traced result."""
    args = _args()
    CachedProgram(TOY, "toy", {"v": 1}, tmp_path)(*args)
    (path,) = tmp_path.glob("toy-*.nsiprog")

    def tamper(header):
        program = header["program"]
        if edit == "unknown_class":
            program["out_tree"][0] = "nsi_jax_never_imported.Evil"
        elif edit == "os_class":
            program["out_tree"][0] = "subprocess.Popen"
        elif edit == "tree_shape":
            program["out_tree"][2].append("*")
        elif edit == "dict_keys":
            program["out_tree"] = ["dict", ["a"], ["*", "*"]]
        elif edit == "key_kind":
            program["out_key_impls"] = [{"__class__": "os.system"}, None]
        elif edit == "key_kind_name":
            program["out_key_impls"] = [None, "os.system"]
        elif edit == "key_on_float":  # y is float32 data, not a key's
            program["out_key_impls"] = ["threefry2x32", "threefry2x32"]
        elif edit == "output_count":  # a tree and key kinds for three outputs; the program has 2
            program["out_key_impls"].append(None)
            program["out_tree"] = ["tuple", None, ["*", "*", "*"]]
        elif edit == "placement":
            program["placement"] = {"axis_names": ["x"], "axis_sizes": [-1], "specs": [0]}
        else:
            del header["program"]

    _edit_header(path, tamper)
    prog = CachedProgram(TOY, "toy", {"v": 1}, tmp_path)
    with pytest.warns(ProgramCacheWarning, match="rebuilding"):
        out = prog(*args)
    assert prog.last_source == "exported" and _leaves_equal(out, TOY(*args))
    assert "nsi_jax_never_imported" not in sys.modules


class _Unregistered(NamedTuple):
    y: jax.Array


def test_an_output_class_not_registered_runs_unstored(tmp_path):
    """A program whose output holds a class nobody registered cannot be stored as data: it
    runs (the exported copy's result), one warning names the class, and no file is left."""
    fn = jax.jit(lambda x: _Unregistered(x * 2.0))
    prog = CachedProgram(fn, "unregistered", {"v": 1}, tmp_path)
    with pytest.warns(ProgramCacheWarning, match="_Unregistered is not registered"):
        out = prog(jnp.arange(3.0))
    assert isinstance(out, _Unregistered) and np.array_equal(out.y, [0.0, 2.0, 4.0])
    assert list(tmp_path.glob("*.nsiprog")) == []


def test_tree_structures_round_trip_as_plain_data(panda):
    """The pytrees nsi_jax's programs take and return, written as JSON and read back, are the
    same structure (dataclass static fields, dict keys, None, nested NamedTuples)."""
    from tuning.objective import EpisodeGrads, LossTerms

    terms = LossTerms(*range(8))
    trees = [
        Out(1, 2),
        EpisodeGrads(0, {"b": 1, "a": {"x": 2, "y": None}}, terms),
        (nsi_jax.Gains.default(panda), [1, (2,)], None),
        loop.EpisodeOutput(nsi_jax.simulation.metrics.EpisodeMetrics(*range(17)), 0),
    ]
    for tree in trees:
        treedef = jax.tree.structure(tree)
        data = json.loads(json.dumps(tree_data.tree_to_data(treedef)))
        assert tree_data.tree_from_data(data) == treedef
    # a class whose name is not registered is refused, whatever it names
    with pytest.raises(ValueError, match="not a registered class"):
        tree_data.tree_from_data(["builtins.eval", None, []])
    # mutated structures (children added or dropped, kinds and static data swapped): each is
    # refused with a ValueError or reads back as a structure that rebuilds itself; none
    # crashes the process (a custom node short of children would crash jaxlib's unflatten)
    rng = np.random.default_rng(0)
    kinds = [
        "tuple",
        "list",
        "dict",
        "None",
        "nsi_jax.law.gains.Gains",
        tree_data._class_name(Out),
    ]
    auxes = [None, ["a"], ["a", "b"], {"tuple": ["inertia", "inertia"]}, {"tuple": []}, 3]
    samples = [tree_data.tree_to_data(jax.tree.structure(t)) for t in trees]

    def mutate(node):
        if node == "*" or rng.random() < 0.5:
            return node if rng.random() < 0.8 else [kinds[rng.integers(6)], None, []]
        kind, aux, children = node
        r = rng.random()
        children = [mutate(c) for c in children]
        if r < 0.2:
            children = children[:-1]
        elif r < 0.4:
            children = [*children, "*"]
        elif r < 0.6:
            kind = kinds[rng.integers(len(kinds))]
        elif r < 0.8:
            aux = auxes[rng.integers(len(auxes))]
        return [kind, aux, children]

    refused = 0
    for i in range(300):
        data = mutate(samples[i % len(samples)])
        try:
            treedef = tree_data.tree_from_data(data)
        except ValueError:
            refused += 1
            continue
        assert jax.tree.structure(treedef.unflatten([0] * treedef.num_leaves)) == treedef
    assert 0 < refused < 300


def test_a_cache_folder_others_can_write_is_named_with_the_fix(tmp_path):
    """New cache folders are private (0700); an existing one that the group or others can
    write gets one warning naming it and the fix."""
    root = tmp_path / "new"
    try:
        assert cache.enable(root) == root
        for folder in (root, root / "xla", root / "programs"):
            assert folder.stat().st_mode & 0o077 == 0, oct(folder.stat().st_mode)
        shared = tmp_path / "shared"
        (shared / "programs").mkdir(parents=True)
        os.chmod(shared / "programs", 0o777)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            cache.enable(shared)
        lines = [str(w.message) for w in caught if issubclass(w.category, cache.CacheFolderWarning)]
        assert len(lines) == 1 and "\n" not in lines[0], lines
        assert f"chmod go-w {shared / 'programs'}" in lines[0]
        with warnings.catch_warnings():
            warnings.simplefilter("error", cache.CacheFolderWarning)
            cache.enable(root)  # private: no warning
    finally:
        suite_xla_cache()


def test_unwritable_folder_warns_and_runs(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    prog = CachedProgram(TOY, "toy", {"v": 1}, blocker / "programs")
    with pytest.warns(ProgramCacheWarning, match="cannot write"):
        out = prog(*_args())
    assert _leaves_equal(out, TOY(*_args()))


def test_pruning_keeps_the_newest(tmp_path):
    for i in range(5):
        (tmp_path / f"p{i}.nsiprog").write_bytes(b"x")
    program_file.prune(tmp_path, keep=3)
    assert len(list(tmp_path.glob("*.nsiprog"))) == 3


def test_robot_digest_sees_the_model(panda):
    """Same robot → same digest (across loads, since it is used across processes); a changed
    model or end-effector limit → a different one."""
    again = nsi_jax.load_robot("panda")
    assert digests.robot_digest(panda) == digests.robot_digest(again)
    heavier = dataclasses.replace(
        again, mjx_model=again.mjx_model.replace(body_mass=again.mjx_model.body_mass * 1.01)
    )
    assert digests.robot_digest(heavier) != digests.robot_digest(panda)
    limited = dataclasses.replace(again, torque_limits=again.torque_limits * 0.5)
    assert digests.robot_digest(limited) != digests.robot_digest(panda)
    assert digests.robot_digest(nsi_jax.load_robot("iiwa14")) != digests.robot_digest(panda)


def test_engine_key_parts_follow_spec_config_and_robot(panda, tmp_path):
    """The episode program's key changes with the spec, the controller config, the envelope
    decimation and the robot (checked on the key, without tracing each variant)."""
    spec = EpisodeSpec()
    cfg = nsi_jax.ControllerConfig()
    args = (nsi_jax.Gains.default(panda), None)
    digests = set()
    variants = [
        (panda, spec, cfg, 10),
        (panda, spec.replace(diverge_error_m=0.3), cfg, 10),
        (panda, spec, dataclasses.replace(cfg, projector="kinematic"), 10),
        (panda, spec, cfg, 5),
        (nsi_jax.load_robot("iiwa14"), spec, cfg, 10),
    ]
    for robot, s, c, dec in variants:
        prog = engine.batch_program(robot, s, c, dec, tmp_path)
        digests.add(prog.digest(prog.ingredients(args)))
    assert len(digests) == len(variants)


def test_engine_through_the_cache_is_bit_identical(panda, tmp_path):
    """The real episode program: written, then loaded by a fresh CachedProgram (as a new
    process would), and both equal to the traced program bit for bit."""
    spec = EpisodeSpec().replace(timing=dataclasses.replace(EpisodeSpec().timing, duration_s=0.03))
    gains = nsi_jax.Gains.default(panda)
    key = jax.random.key(11)
    traced = engine.simulate(panda, gains, spec, key, 3, program_dir=None)
    cached = engine.simulate(panda, gains, spec, key, 3, program_dir=tmp_path)
    prog = engine.batch_program(panda, spec, nsi_jax.ControllerConfig(), 10, tmp_path)
    assert prog.last_source == "exported"
    assert len(list(tmp_path.glob("episodes-panda-*.nsiprog"))) == 1
    fresh = CachedProgram(prog.fn, prog.name, prog.key_parts, tmp_path)
    eps = engine.sample_program(panda, spec, tmp_path)(key, jnp.arange(3))
    loaded = fresh(gains, eps)
    assert fresh.last_source == "loaded"
    for name in traced.metrics._fields:
        a, b = getattr(traced.metrics, name), getattr(cached.metrics, name)
        assert np.array_equal(a, b), name
        assert np.array_equal(a, np.asarray(getattr(loaded.metrics, name))), name
    assert np.array_equal(traced.envelope, cached.envelope)


def test_enable_after_the_first_compile_takes_effect(tmp_path):
    """JAX reads its cache settings at the first compile of a process; cache.enable() called
    after one (a notebook that compiles before enabling, the suite's fixtures switching folders)
    must still send later executables to the new folder. Fresh process: JAX's cache state is
    per process."""
    import subprocess
    import sys

    code = (
        "import jax, jax.numpy as jnp\n"
        "from nsi_jax.runtime import cache\n"
        "jax.config.update('jax_enable_compilation_cache', False)\n"
        "jax.jit(lambda x: x + 1)(1.0)  # first compile: JAX sets its cache up, switched off\n"
        f"cache.enable({str(tmp_path)!r})\n"
        "jax.config.update('jax_persistent_cache_min_compile_time_secs', 0)\n"
        "jax.jit(lambda x: jnp.sin(x) * 2)(1.0)\n"
        f"print(len(list(__import__('pathlib').Path({str(tmp_path / 'xla')!r}).iterdir())))\n"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    assert int(p.stdout.strip().splitlines()[-1]) >= 1, p.stdout


def test_a_copied_cache_folder_still_serves_its_executables(tmp_path):
    """The XLA cache's keys do not depend on where the folder is: a folder copied elsewhere (a
    CI cache restored to another path, a container image) hits on every program it holds.
    (JAX's default put the GPU autotuning cache's path, inside the folder, into every key: the
    copy missed on all of them and compiled everything again.)"""
    import shutil
    import subprocess
    import sys

    def compile_in(folder) -> None:
        code = (
            "import jax, jax.numpy as jnp\n"
            "from nsi_jax.runtime import cache\n"
            f"cache.enable({str(folder)!r})\n"
            "jax.config.update('jax_persistent_cache_min_compile_time_secs', 0)\n"
            "jax.jit(lambda x: jnp.cos(x) * 3 + x)(1.0)\n"
        )
        p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
        assert p.returncode == 0, p.stderr[-2000:]

    compile_in(tmp_path / "a")
    entries = sorted(p.name for p in (tmp_path / "a" / "xla").iterdir())
    assert entries, "nothing was written to the XLA cache"
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    compile_in(tmp_path / "b")
    assert sorted(p.name for p in (tmp_path / "b" / "xla").iterdir()) == entries


# -- the stored executable and warm starts in the background -----------------------------------


def test_prefetch_serves_the_first_call_only_when_the_key_matches(tmp_path):
    args = _args()
    CachedProgram(TOY, "toy", {"v": 1}, tmp_path)(*args)
    prefetch.remember(tmp_path, {"command": "toy"})
    (path,) = prefetch.recall(tmp_path, {"command": "toy"})  # this folder's entries only
    assert path.name.startswith("toy-") and prefetch.recall(tmp_path, {"other": 1}) == []
    # a note naming files outside the folder: skipped (only this folder's entries are read)
    hint = prefetch._hint_path(tmp_path, {"command": "elsewhere"})
    hint.write_text(json.dumps(["../x.nsiprog", str(tmp_path / "y.nsiprog"), path.name]))
    assert prefetch.recall(tmp_path, {"command": "elsewhere"}) == [path]
    prefetch.prefetch([path, tmp_path / "missing.nsiprog"])
    prog = CachedProgram(TOY, "toy", {"v": 1}, tmp_path)
    out = prog(*args)
    assert path not in prefetch._PREFETCHED  # taken by the call
    assert prog.last_source == "loaded" and prog.last_prefetched
    assert _leaves_equal(out, TOY(*args))  # the typed key in and out included
    # a prefetched file under another key's name is read but not used: the call's own key rules
    other = CachedProgram(TOY, "toy", {"v": 2}, tmp_path)
    wrong = other.path_for(other.digest(other.ingredients(args)))
    wrong.write_bytes(path.read_bytes())  # the {"v": 1} program filed under {"v": 2}'s name
    prefetch.prefetch([wrong])
    with pytest.warns(ProgramCacheWarning, match="ingredients differ"):
        other(*args)
    assert other.last_source == "exported" and not other.last_prefetched


def test_an_entry_a_live_program_holds_is_not_prefetched_again(tmp_path):
    """While a program of this process holds an entry loaded, prefetching that entry is
    skipped: nobody would take the copy (a second tuner of the same problem runs the first
    one's program), which stayed compiled, about 1 GB for a gradient program. Once the
    program is gone, the entry is prefetched again."""
    args = _args()
    prog = CachedProgram(TOY, "toy", {"v": 1}, tmp_path)
    prog(*args)
    (path,) = tmp_path.glob("toy-*.nsiprog")
    prefetch.prefetch([path])
    assert path not in prefetch._PREFETCHED
    del prog
    prefetch.prefetch([path])
    assert path in prefetch._PREFETCHED
    again = CachedProgram(TOY, "toy", {"v": 1}, tmp_path)
    assert _leaves_equal(again(*args), TOY(*args)) and again.last_prefetched


_SHARDED_PREFETCH = """
import json, sys
import jax, jax.numpy as jnp, numpy as np
import jax.monitoring as monitoring
from nsi_jax.runtime import cache, prefetch
from nsi_jax.simulation.layout import EpisodeLayout
from nsi_jax.runtime.program_cache import CachedProgram

folder, mode = sys.argv[1], sys.argv[2]
cache.enable(folder)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
counts = {"hits": 0, "misses": 0}
names = {"/jax/compilation_cache/cache_hits": "hits",
         "/jax/compilation_cache/cache_misses": "misses"}
def count(event, **_):
    if event in names:
        counts[names[event]] += 1
monitoring.register_event_listener(count)
prog = CachedProgram(
    jax.jit(lambda w, x: jnp.tanh(x * w[0]) + x.sum(axis=1, keepdims=True)),
    "sharded", {"v": 1}, cache.program_dir())
layout = EpisodeLayout.over_devices(6)
x = layout.put(np.arange(24, dtype=np.float32).reshape(6, 4) / 10)
w = jnp.asarray([0.5, 2.0], jnp.float32)  # replicated: committed to no device
if mode == "prefetch":
    prefetch.prefetch(prefetch.recall(cache.program_dir(), {"c": 1}))
out = prog(w, x)
prefetch.remember(cache.program_dir(), {"c": 1})
print(json.dumps({"devices": len(jax.devices()), "source": prog.last_source,
                  "prefetched": prog.last_prefetched, "counts": counts,
                  "sharding": str(out.sharding.spec), "out": np.asarray(out).tolist()}))
"""


def test_prefetch_of_a_program_sharded_over_two_devices(tmp_path):
    """With one CPU device per core (the default), the episode program's inputs are sharded;
    its prefetch must compile it for that placement, the same XLA program as the call's (a
    hit in JAX's persistent cache the first run filled: before this, a miss that recompiled),
    and hand it to the first call, which then gives the first run's result bit for bit."""
    env = {**os.environ, "NSI_JAX_CPU_DEVICES": "2"}

    def run(mode):
        p = subprocess.run(
            [sys.executable, "-c", _SHARDED_PREFETCH, str(tmp_path), mode],
            capture_output=True,
            text=True,
            timeout=300,
            env=env,
        )
        assert p.returncode == 0, p.stderr[-2000:]
        return json.loads(p.stdout.strip().splitlines()[-1])

    first, second = run("first"), run("prefetch")
    assert first["devices"] == second["devices"] == 2
    assert first["source"] == "exported" and not first["prefetched"]
    assert second["source"] == "loaded" and second["prefetched"]
    assert second["counts"]["misses"] == 0 and second["counts"]["hits"] >= 1, second
    assert second["sharding"] == first["sharding"] == "P('episodes',)"
    assert second["out"] == first["out"]


_EXIT_DURING_PREFETCH = """
import atexit, sys, threading
from nsi_jax.runtime import prefetch
# registered before the prefetch, so it runs after the prefetch module's own exit hook (LIFO)
atexit.register(lambda: print("alive at exit:", any(
    t.is_alive() for t in threading.enumerate()
    if t.name.startswith(prefetch.PREFETCH_THREAD))))
prefetch.prefetch([sys.argv[1]])
sys.exit(0)  # at once: the prefetch is still reading and compiling
"""


def test_exit_waits_for_a_prefetch_in_flight(tmp_path):
    """A process that exits (Ctrl-C, an error) while a prefetch compiles waits for it: a daemon
    thread inside XLA at interpreter shutdown can abort the process ("terminate called ...",
    exit 134; seen once in the suite). The exit hook has joined the thread (none alive after
    it) and the process exits 0."""
    CachedProgram(TOY, "toy", {"v": 1}, tmp_path)(*_args())
    (path,) = tmp_path.glob("toy-*")
    p = subprocess.run(
        [sys.executable, "-c", _EXIT_DURING_PREFETCH, str(path)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert p.returncode == 0, p.stderr[-2000:]
    assert "alive at exit: False" in p.stdout, p.stdout
    assert "terminate called" not in p.stderr


def test_the_warm_start_hint_ignores_options_that_change_no_program():
    from nsi_jax import cli
    from nsi_jax.cli import caches

    def hint(*extra):
        argv = ["simulate", "--robot", "panda", "--episodes", "8", *extra]
        return caches.program_hint("simulate", cli.build_parser().parse_args(argv))

    base = hint("--out", "a", "--seed", "1")
    assert base == hint("--out", "b", "--seed", "2", "--no-progress", "--overwrite")
    assert base != hint("--out", "a", "--duration", "0.5")  # another program: another hint
    assert base["command"] == "simulate" and "out" not in base and "seed" not in base
