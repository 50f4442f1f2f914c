"""LabVIEW's trajectorymat CSV: one row per point, X (m), Y (m), Psi (rad), Vref (m/s).

Autobike's ``Startup_labview_v2.m`` writes the reference trajectory with ``csvwrite``: no
header, four comma-separated numbers per row, X east and Y north of the start in metres,
the path heading Psi in radians (counter-clockwise from east) and the reference speed
Vref in m/s. ``parse_trajectory_csv`` checks every row and names the rows it refuses;
``TrajectoryTable.preview()`` gives what an operator looks at before choosing it (points,
length, speed range). The controller's path comes from these points through
``core.control.trajectory.make_trajectory`` (the table shape), never from a copy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from core.autobike.errors import AutobikeFileError, decode_text, read_bounded

MAX_TRAJECTORY_BYTES = 8 * 1024 * 1024
MAX_TRAJECTORY_ROWS = 100_000
MAX_COORDINATE_M = 100_000.0
MAX_VREF_M_S = 15.0  # trajectory.reference_speed_m_s allows up to 15 m/s
MAX_PROBLEMS = 20


@dataclass(frozen=True)
class TrajectoryTable:
    """A trajectorymat table: per row X (m), Y (m), Psi (rad), Vref (m/s)."""

    x_m: tuple[float, ...]
    y_m: tuple[float, ...]
    psi_rad: tuple[float, ...]
    vref_m_s: tuple[float, ...]
    source: str = "<trajectory>"
    warnings: tuple[str, ...] = ()

    @property
    def points(self) -> tuple[tuple[float, float], ...]:
        return tuple(zip(self.x_m, self.y_m, strict=True))

    @property
    def length_m(self) -> float:
        return sum(
            math.hypot(self.x_m[i + 1] - self.x_m[i], self.y_m[i + 1] - self.y_m[i]) for i in range(len(self.x_m) - 1)
        )

    @property
    def reference_speed_m_s(self) -> float:
        """The speed a constant-speed run uses: the mean Vref (all rows agree in Autobike's files)."""
        return sum(self.vref_m_s) / len(self.vref_m_s)

    def preview(self) -> dict[str, Any]:
        """Points, length (m), speed range (m/s) and extent (m): what the console shows."""
        return {
            "source": self.source,
            "rows": len(self.x_m),
            "length_m": self.length_m,
            "speed_min_m_s": min(self.vref_m_s),
            "speed_max_m_s": max(self.vref_m_s),
            "x_range_m": [min(self.x_m), max(self.x_m)],
            "y_range_m": [min(self.y_m), max(self.y_m)],
            "points": [list(p) for p in self.points],
            "warnings": list(self.warnings),
        }


def parse_trajectory_csv(text: str, source: str = "<trajectory>") -> TrajectoryTable:
    """Parse and check a trajectorymat CSV; raises AutobikeFileError naming each bad row (1-based)."""
    problems: list[str] = []
    rows: list[tuple[float, float, float, float]] = []
    lines = text.splitlines()
    if len(lines) > MAX_TRAJECTORY_ROWS:
        raise AutobikeFileError(source, [f"{len(lines)} rows, more than the {MAX_TRAJECTORY_ROWS} allowed"])
    for n, line in enumerate(lines, start=1):
        if len(problems) >= MAX_PROBLEMS:
            problems.append("stopped after 20 problems")
            break
        if not line.strip():
            continue
        fields = [f.strip() for f in line.split(",")]
        if len(fields) != 4:
            problems.append(f"row {n}: {len(fields)} columns, expected 4 (X m, Y m, Psi rad, Vref m/s)")
            continue
        try:
            values = [float(f) for f in fields]
        except ValueError:
            if n == 1:
                problems.append(f"row {n}: not numbers ({line[:60]!r}); trajectorymat files have no header")
            else:
                problems.append(f"row {n}: not numbers ({line[:60]!r})")
            continue
        x, y, psi, vref = values
        if not all(math.isfinite(v) for v in values):
            problems.append(f"row {n}: not finite ({line[:60]!r})")
        elif abs(x) > MAX_COORDINATE_M or abs(y) > MAX_COORDINATE_M:
            problems.append(f"row {n}: X, Y beyond {MAX_COORDINATE_M:g} m")
        elif abs(psi) > 4 * math.pi:
            problems.append(f"row {n}: Psi {psi:g} rad is not a heading in radians (degrees?)")
        elif not 0.0 <= vref <= MAX_VREF_M_S:
            problems.append(f"row {n}: Vref {vref:g} m/s outside 0..{MAX_VREF_M_S:g} m/s")
        else:
            rows.append((x, y, psi, vref))
    if problems:
        raise AutobikeFileError(source, problems)
    if len(rows) < 2:
        raise AutobikeFileError(source, [f"{len(rows)} point(s): a trajectory needs at least 2"])
    warnings: list[str] = []
    repeats = [i + 1 for i in range(1, len(rows)) if rows[i][:2] == rows[i - 1][:2]]
    if repeats:
        warnings.append(f"{len(repeats)} row(s) repeat the previous point (first: row {repeats[0]}); they are skipped")
    if len({r[:2] for r in rows}) < 2:
        raise AutobikeFileError(source, ["every row is the same point"])
    if all(r[3] == 0.0 for r in rows):
        warnings.append("Vref is 0 on every row: give the speed (--speed)")
    cols = list(zip(*rows, strict=True))
    return TrajectoryTable(
        x_m=tuple(cols[0]), y_m=tuple(cols[1]), psi_rad=tuple(cols[2]), vref_m_s=tuple(cols[3]),
        source=source, warnings=tuple(warnings),
    )


def parse_trajectory_bytes(data: bytes, source: str = "<trajectory>") -> TrajectoryTable:
    return parse_trajectory_csv(decode_text(data, source, MAX_TRAJECTORY_BYTES), source)


def read_trajectory_csv(path: str | Path) -> TrajectoryTable:
    """Read and check a trajectorymat file; raises AutobikeFileError."""
    p = Path(path)
    data = read_bounded(p, MAX_TRAJECTORY_BYTES)
    return parse_trajectory_bytes(data, str(p))


def format_trajectory_csv(table: TrajectoryTable) -> str:
    """The table back in trajectorymat form (as ``csvwrite`` writes it)."""
    return "".join(
        f"{x:.10g},{y:.10g},{p:.10g},{v:.10g}\n"
        for x, y, p, v in zip(table.x_m, table.y_m, table.psi_rad, table.vref_m_s, strict=True)
    )
