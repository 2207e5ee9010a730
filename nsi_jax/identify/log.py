"""A robot log (:class:`RobotLog`): time, joint positions, velocities and commanded torques.

CSV columns: ``t`` [s], ``q_1 … q_n`` [rad], ``dq_1 … dq_n`` [rad/s], ``tau_1 … tau_n`` [Nm]
(the commanded joint torque), joints in the order of ``nsi-jax robot inspect``. Every check
raises a :class:`~nsi_jax.errors.LogError` naming the column and the fix.
"""

from __future__ import annotations

import csv
import dataclasses
import io
from pathlib import Path

import numpy as np

from nsi_jax.errors import LogError
from nsi_jax.runtime.atomic import write_text

from .names import GRAVITY_MODES

# a sample period that differs from the median by more than this fraction is "uneven"
UNEVEN_TOLERANCE = 0.05


@dataclasses.dataclass(frozen=True, eq=False)
class RobotLog:
    """A checked log of T samples of an n-joint arm (numpy, float64).

    Attributes:
      t_s: (T,) strictly increasing, evenly spaced sample times [s].
      q_rad: (T, n) joint positions; qdot_rad_s: (T, n) joint velocities.
      tau_Nm: (T, n) commanded joint torque at each sample.
      gravity: "added-by-robot" (the robot adds the nominal gravity to ``tau_Nm``, as on a
        Franka) or "in-command" (``tau_Nm`` already holds it).
    """

    t_s: np.ndarray
    q_rad: np.ndarray
    qdot_rad_s: np.ndarray
    tau_Nm: np.ndarray
    gravity: str = "added-by-robot"

    @property
    def n(self) -> int:
        return self.q_rad.shape[1]

    @property
    def dt_s(self) -> float:
        return float(np.median(np.diff(self.t_s)))

    def __len__(self) -> int:
        return self.t_s.shape[0]


def columns(n: int) -> list[str]:
    """The CSV header of an ``n``-joint log."""
    return ["t", *(f"{p}_{i + 1}" for p in ("q", "dq", "tau") for i in range(n))]


def check(log: RobotLog, n: int, where: str = "log") -> RobotLog:
    """``log`` if it is usable for an ``n``-joint robot; LogError naming the column otherwise."""
    if log.gravity not in GRAVITY_MODES:
        raise LogError(f"--gravity: unknown {log.gravity!r}; choose one of {list(GRAVITY_MODES)}")
    for name, a in (("q", log.q_rad), ("dq", log.qdot_rad_s), ("tau", log.tau_Nm)):
        if a.ndim != 2 or a.shape[1] != n:
            got = a.shape[1] if a.ndim == 2 else "?"
            raise LogError(
                f"{where}: {got} '{name}_i' columns for a {n}-joint robot; log the arm joints "
                f"{name}_1 … {name}_{n} in the order of `nsi-jax robot inspect`"
            )
        if a.shape[0] != log.t_s.shape[0]:
            raise LogError(f"{where}: column '{name}_1' has {a.shape[0]} rows, 't' has {len(log)}")
    for name, a in (("t", log.t_s[:, None]), ("q", log.q_rad), ("dq", log.qdot_rad_s)):
        _finite(where, name, a)
    _finite(where, "tau", log.tau_Nm)
    if len(log) < 3:
        raise LogError(f"{where}: {len(log)} rows; a fit needs a log of at least a second")
    dt = np.diff(log.t_s)
    bad = np.flatnonzero(dt <= 0)
    if bad.size:
        r = int(bad[0]) + 1
        raise LogError(
            f"{where}: column 't' is not increasing at row {r + 1} ({log.t_s[r - 1]} -> "
            f"{log.t_s[r]}); sort the log by time and drop repeated samples"
        )
    med = float(np.median(dt))
    uneven = np.flatnonzero(np.abs(dt - med) > UNEVEN_TOLERANCE * med)
    if uneven.size:
        r = int(uneven[0]) + 1
        raise LogError(
            f"{where}: column 't' is unevenly spaced ({uneven.size} gaps differ from the median "
            f"period {med * 1e3:.3g} ms by more than {UNEVEN_TOLERANCE:.0%}, first at row "
            f"{r + 1}); refused, not resampled: resample the log to a fixed rate (the torque "
            f"loop's) or cut out the gaps"
        )
    return log


def _finite(where: str, name: str, a: np.ndarray) -> None:
    bad = np.argwhere(~np.isfinite(a))
    if bad.size:
        r, j = (int(v) for v in bad[0])
        col = name if name == "t" else f"{name}_{j + 1}"
        raise LogError(
            f"{where}: column '{col}' is NaN or infinite at row {r + 2} (line {r + 2} of the "
            f"file, {len(bad)} such values); drop or interpolate those rows"
        )


def read_csv(path: str | Path, n: int, gravity: str = "added-by-robot") -> RobotLog:
    """Read and :func:`check` a CSV log of an ``n``-joint arm."""
    p = Path(path)
    if not p.is_file():
        raise LogError(f"{p}: file not found")
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise LogError(f"{p}: cannot read: {e}") from e
    rows = list(csv.reader(io.StringIO(text)))
    if not rows:
        raise LogError(f"{p}: empty; expected a header {columns(n)[:3]} … and one row a sample")
    header = [h.strip() for h in rows[0]]
    want = columns(n)
    missing = [c for c in want if c not in header]
    if missing:
        extra = [c for c in header if c not in want]
        hint = f" (unknown columns {extra[:4]}: misnamed?)" if extra else ""
        raise LogError(
            f"{p}: missing column(s) {missing[:6]}{hint}; a log of this {n}-joint robot has "
            f"columns t, q_1…q_{n}, dq_1…dq_{n}, tau_1…tau_{n}"
        )
    extra_joints = [c for c in header if c.split("_")[-1].isdigit() and c not in want]
    if extra_joints:
        raise LogError(
            f"{p}: column(s) {extra_joints[:4]} beyond joint {n}: the robot has {n} arm joints; "
            f"log only those (in the order of `nsi-jax robot inspect`) or pick the right --robot"
        )
    idx = [header.index(c) for c in want]
    data = np.empty((len(rows) - 1, len(want)))
    for r, row in enumerate(rows[1:]):
        for k, i in enumerate(idx):
            try:
                data[r, k] = float(row[i])
            except (IndexError, ValueError):
                cell = row[i] if i < len(row) else "(missing)"
                raise LogError(
                    f"{p}: column '{want[k]}' at line {r + 2} is {cell!r}, not a number; "
                    f"fix or drop that row"
                ) from None
    log = RobotLog(
        t_s=data[:, 0],
        q_rad=data[:, 1 : 1 + n],
        qdot_rad_s=data[:, 1 + n : 1 + 2 * n],
        tau_Nm=data[:, 1 + 2 * n :],
        gravity=gravity,
    )
    return check(log, n, where=str(p))


def to_csv_text(log: RobotLog) -> str:
    """The CSV text of ``log`` (full float precision)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns(log.n))
    for row in np.concatenate(
        [log.t_s[:, None], log.q_rad, log.qdot_rad_s, log.tau_Nm], axis=1
    ).tolist():
        w.writerow([repr(v) for v in row])
    return buf.getvalue()


def write_csv(log: RobotLog, path: str | Path, overwrite: bool = False) -> Path:
    """Write ``log`` as CSV, atomically; an existing file is kept unless ``overwrite``."""
    p = Path(path)
    if p.exists() and not overwrite:
        raise LogError(f"{p}: exists; choose another path or pass overwrite")
    return write_text(p, to_csv_text(log), overwrite=overwrite)
