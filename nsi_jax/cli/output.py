"""What the commands show: one-line errors and the progress bar over episodes."""

from __future__ import annotations

import sys
import threading
import time


def one_line(text: str) -> str:
    """``text`` with every run of white space (newlines included) made one space."""
    return " ".join(str(text).split())


def error_line(error) -> str:
    """The line a command prints on stderr for a user error (exit status 2)."""
    return f"nsi-jax: error: {one_line(error)}"


class Progress:
    """tqdm bar over episodes; says "compiling" (refreshing its clock) until the first chunk.

    Disabled, it only records the first chunk's time (and tqdm is not imported)."""

    def __init__(self, total: int, enabled: bool):
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(
                total=total,
                unit="ep",
                desc="compiling + first chunk",
                file=sys.stderr,
                dynamic_ncols=True,
            )
        self.t0 = time.perf_counter()
        self.first_chunk_s: float | None = None
        self.first_chunk_episodes = 0
        self._done = threading.Event()
        self._thread = None
        if enabled and sys.stderr.isatty():  # keep the clock running while XLA compiles
            self._thread = threading.Thread(target=self._tick, daemon=True)
            self._thread.start()

    def _tick(self) -> None:
        while not self._done.wait(0.5):
            self.bar.refresh()

    def __call__(self, done: int, total: int) -> None:
        if self.first_chunk_s is None:
            self.first_chunk_s = time.perf_counter() - self.t0
            self.first_chunk_episodes = done
            self._done.set()
            if self.bar is not None:
                self.bar.set_description("simulating")
        if self.bar is not None:
            self.bar.update(done - self.bar.n)

    def close(self) -> None:
        self._done.set()
        if self._thread is not None:
            self._thread.join()
        if self.bar is not None:
            self.bar.close()
