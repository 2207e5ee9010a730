"""Phase times of one command-line run (``nsi-jax simulate --timings``).

:class:`Phases` times the command's own phases (``with phases("load_robot"): ...``) and, once
jax is imported, listens to jax's monitoring events to split the compile work into Python
tracing (``trace``), lowering to StableHLO (``lower``) and XLA compilation or loading from the
persistent cache (``compile``), for the whole process and inside each phase. Nested events (a
jit traced inside another) are counted once: each figure is the length of the union of the
event's time spans. The record printed on stderr is ``nsi-jax: timings {json}``, which
``nsi-jax bench startup`` reads back with :func:`parse_line`. Imports nothing heavy itself.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

PREFIX = "nsi-jax: timings "

# jax monitoring event -> our name (the *_EVENT constants of jax._src.dispatch)
JAX_EVENTS = {
    "/jax/core/compile/jaxpr_trace_duration": "trace",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
    "/jax/core/compile/backend_compile_duration": "compile",
}
_COUNTED = {
    "/jax/compilation_cache/cache_hits": "cache_hits",
    "/jax/compilation_cache/cache_misses": "cache_misses",
}

Span = tuple[float, float]


def union_length(spans: list[Span], lo: float = float("-inf"), hi: float = float("inf")) -> float:
    """Length [s] covered by possibly overlapping (start, end) intervals, clipped to [lo, hi]."""
    total, reached = 0.0, lo
    for a, b in sorted(spans):
        a, b = max(a, reached), min(b, hi)
        if b > a:
            total += b - a
            reached = b
    return total


class Phases:
    """Wall-clock phases [s] of this process, in the order they were first entered."""

    def __init__(self) -> None:
        self.t0 = time.time()
        self.times: dict[str, float] = {}
        self.intervals: dict[str, list[Span]] = {}
        self.spans: dict[str, list[Span]] = {p: [] for p in JAX_EVENTS.values()}
        self.counts: dict[str, int] = dict.fromkeys(_COUNTED.values(), 0)
        self._listening = False

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        """Time the ``with`` block as phase ``name`` (times of a repeated name add up)."""
        t = time.time()
        try:
            yield
        finally:
            end = time.time()
            self.times[name] = self.times.get(name, 0.0) + end - t
            self.intervals.setdefault(name, []).append((t, end))

    def _on_span(self, event: str, start: float, end: float, **_: Any) -> None:
        kind = JAX_EVENTS.get(event)
        if kind is not None:
            self.spans[kind].append((start, end))

    def _on_event(self, event: str, **_: Any) -> None:
        key = _COUNTED.get(event)
        if key is not None:
            self.counts[key] += 1

    def listen_to_jax(self) -> None:
        """Start recording jax's trace / lower / compile spans (call after importing jax)."""
        import jax.monitoring

        jax.monitoring.register_event_time_span_listener(self._on_span)
        jax.monitoring.register_event_listener(self._on_event)
        self._listening = True

    def stop(self) -> None:
        """Unregister the jax listeners (a no-op if :meth:`listen_to_jax` was not called)."""
        if not self._listening:
            return
        import jax.monitoring

        jax.monitoring.unregister_event_time_span_listener(self._on_span)
        jax.monitoring.unregister_event_listener(self._on_event)
        self._listening = False

    def as_dict(self) -> dict[str, Any]:
        """``phases_s`` {phase: s}, ``jax_s`` {trace, lower, compile} over the process,
        ``jax_by_phase_s`` {phase: {trace, lower, compile}}, ``total_s`` since construction,
        ``counts`` (persistent-cache hits and misses)."""
        by_phase = {
            name: {
                kind: round(sum(union_length(s, a, b) for a, b in ivs), 4)
                for kind, s in self.spans.items()
            }
            for name, ivs in self.intervals.items()
        }
        return {
            "phases_s": {k: round(v, 4) for k, v in self.times.items()},
            "jax_s": {k: round(union_length(s), 4) for k, s in self.spans.items()},
            "jax_by_phase_s": by_phase,
            "total_s": round(time.time() - self.t0, 4),
            "counts": dict(self.counts),
        }

    def line(self) -> str:
        """The one-line record: ``nsi-jax: timings {json}``."""
        return PREFIX + json.dumps(self.as_dict(), sort_keys=True)


def parse_line(text: str) -> dict[str, Any] | None:
    """The last ``nsi-jax: timings {...}`` record in ``text`` (a process's stderr), or None."""
    for ln in reversed(text.splitlines()):
        if ln.startswith(PREFIX):
            try:
                doc = json.loads(ln[len(PREFIX) :])
            except json.JSONDecodeError:
                return None
            return doc if isinstance(doc, dict) else None
    return None
