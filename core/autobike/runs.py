"""Past runs for the console: each run's outcome, and what a player reads from it (series, frames, track).

Works on any of our MCAP runs: recorded by the runtime, imported from an Autobike log, or
replayed. ``run_outcome`` gives what the Logs view lists: the kind (``recorded``,
``imported``, ``replayed``, from the ``scooterdeck.run`` metadata's ``source``), duration,
the last stop's reason (the supervisor's last transition to STOPPING, ESTOP or FAULT; an
imported log's last ERROR line), the largest |roll| and the distance travelled (the
estimate's positions; an imported log's on-board estimate). ``RunView`` holds one run in
memory, indexed by topic and time, for a player: ``series`` (a field over time, thinned
to a number of points; ``name.i`` is a vector's element), ``frame`` (the newest message
of each topic at a time: the state the map, the 3D view and the plots show at the scrub
position) and ``track`` (the path).
Times are seconds on the run's loop clock (``t_s``).
"""

from __future__ import annotations

import bisect
import itertools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from core.autobike.mcap_io import RunFile, read_run
from core.messages import GnssFix, LeanSteerEstimate, SegwayEstimate, SupervisorEvent, SupervisorState
from core.runtime import foxglove

STOP_STATES = (SupervisorState.STOPPING, SupervisorState.ESTOP, SupervisorState.FAULT)
KINDS = {"autobike-import": "imported", "replay": "replayed"}
MAX_SERIES_POINTS = 20_000


@dataclass(frozen=True)
class RunOutcome:
    name: str
    kind: str
    vehicle: str | None
    start_time: str | None
    duration_s: float
    last_stop_reason: str | None
    max_roll_deg: float | None
    distance_m: float | None
    messages: int

    def as_json(self) -> dict[str, Any]:
        return dict(self.__dict__)


MAX_TRAVEL_SPEED_M_S = 30.0
"""Steps of the estimate faster than this (m/s) are frame jumps, not distance (``outcome``)."""


def _t(message: BaseModel, epoch_ns: int) -> float:
    t = getattr(message, "t_s", None)
    if t is not None:
        return float(t)
    stamp = getattr(message, "timestamp", None)
    if isinstance(stamp, foxglove.Time):
        return (stamp.to_ns() - epoch_ns) / 1e9
    return 0.0


def _field(message: BaseModel, name: str) -> Any:
    """A field of a message; ``name.i`` is element i of a vector field (``gyro_rad_s.2``)."""
    base, _, index = name.partition(".")
    value = getattr(message, base, None)
    if index:
        if not index.isdigit() or not isinstance(value, tuple) or int(index) >= len(value):
            return None
        return value[int(index)]
    return value


class RunView:
    """One run in memory, each topic's messages in time order (see the module docstring)."""

    def __init__(self, run: RunFile, name: str) -> None:
        self.run = run
        self.name = name
        self.by_topic: dict[str, list[BaseModel]] = {}
        self.times: dict[str, list[float]] = {}
        for topic, message in run.messages:
            self.by_topic.setdefault(topic, []).append(message)
        for topic, messages in self.by_topic.items():
            pairs = sorted(((_t(m, run.epoch_ns), i) for i, m in enumerate(messages)))
            self.by_topic[topic] = [messages[i] for _, i in pairs]
            self.times[topic] = [t for t, _ in pairs]
        # the span of the data (log lines may lie before it: LabVIEW's "Run started")
        all_t = [t for topic, ts in self.times.items() if topic != "/log" for t in ts]
        self.t_start = min(all_t) if all_t else 0.0
        self.t_end = max(all_t) if all_t else 0.0

    @classmethod
    def load(cls, path: Path) -> RunView:
        return cls(read_run(path), path.stem)

    @property
    def topics(self) -> dict[str, int]:
        return {t: len(m) for t, m in sorted(self.by_topic.items())}

    def estimate_topic(self) -> str | None:
        for topic in ("/estimate", "/onboard/estimate"):
            if self.by_topic.get(topic):
                return topic
        return None

    def series(self, topic: str, fields: list[str], t0: float | None = None, t1: float | None = None,
               max_points: int = 2000) -> dict[str, Any]:
        """``fields`` of ``topic`` over [t0, t1], every k-th message so at most ``max_points`` remain."""
        if topic not in self.by_topic:
            raise KeyError(f"the run has no topic {topic!r}")
        messages, times = self.by_topic[topic], self.times[topic]
        lo = 0 if t0 is None else bisect.bisect_left(times, t0)
        hi = len(times) if t1 is None else bisect.bisect_right(times, t1)
        n = max(0, hi - lo)
        step = max(1, math.ceil(n / max(1, min(max_points, MAX_SERIES_POINTS))))
        picked = range(lo, hi, step)
        sample = messages[lo] if n else None
        for f in fields:
            if sample is not None and not isinstance(_field(sample, f), int | float):
                raise KeyError(f"{topic} has no numeric field {f!r} (a vector's element is 'name.0')")
        return {
            "topic": topic,
            "t_s": [times[i] for i in picked],
            "fields": {f: [float(_field(messages[i], f)) for i in picked] for f in fields},
            "stride": step,
        }

    def frame(self, t_s: float, topics: list[str] | None = None) -> dict[str, Any]:
        """The newest message of each topic at or before ``t_s`` (as JSON-ready dicts)."""
        out: dict[str, Any] = {}
        for topic in topics or list(self.by_topic):
            times = self.times.get(topic)
            if not times:
                continue
            j = bisect.bisect_right(times, t_s + 1e-9)
            if j:
                out[topic] = self.by_topic[topic][j - 1].model_dump(mode="json")
        return out

    def track(self, max_points: int = 2000) -> dict[str, Any]:
        """The path (x, y in m, from the estimate) and the GNSS fixes (lat, lon in deg)."""
        topic = self.estimate_topic()
        xy: dict[str, Any] = {"topic": topic, "t_s": [], "x_m": [], "y_m": []}
        if topic is not None:
            s = self.series(topic, ["x_m", "y_m"], max_points=max_points)
            xy = {"topic": topic, "t_s": s["t_s"], "x_m": s["fields"]["x_m"], "y_m": s["fields"]["y_m"]}
        fixes = self.by_topic.get("/gnss", [])
        step = max(1, math.ceil(len(fixes) / max(1, max_points)))
        return {
            **xy,
            "gnss": [[m.lat_deg, m.lon_deg] for m in fixes[::step] if isinstance(m, GnssFix)],
        }

    def outcome(self) -> RunOutcome:
        meta = self.run.metadata.get("scooterdeck.run", {})
        kind = KINDS.get(meta.get("source", ""), "recorded")
        reason = None
        for e in self.by_topic.get("/supervisor/events", []):
            if isinstance(e, SupervisorEvent) and e.state in STOP_STATES and e.state != e.previous:
                reason = e.reason
        if reason is None:
            for line in self.by_topic.get("/log", []):
                if isinstance(line, foxglove.Log) and line.level >= foxglove.LogLevel.ERROR:
                    reason = line.message
        est = [m for m in self.by_topic.get(self.estimate_topic() or "", [])
               if isinstance(m, LeanSteerEstimate | SegwayEstimate)]
        max_roll = None
        distance = None
        if est:
            rolls = [abs(m.roll_rad) for m in est if isinstance(m, LeanSteerEstimate) and math.isfinite(m.roll_rad)]
            max_roll = math.degrees(max(rolls)) if rolls else None
            d = 0.0
            for a, b in itertools.pairwise(est):
                step = math.hypot(b.x_m - a.x_m, b.y_m - a.y_m)
                dt = b.t_s - a.t_s
                # a jump faster than any vehicle here is the estimate's frame moving (an on-board
                # filter re-anchoring at its first GNSS fix, a reset), not distance travelled
                if math.isfinite(step) and (dt > 0 and step / dt <= MAX_TRAVEL_SPEED_M_S):
                    d += step
            distance = d
        return RunOutcome(
            name=self.name, kind=kind, vehicle=meta.get("vehicle"), start_time=meta.get("start_time"),
            duration_s=self.t_end - self.t_start, last_stop_reason=reason, max_roll_deg=max_roll,
            distance_m=distance, messages=sum(len(m) for m in self.by_topic.values()),
        )


def run_outcome(path: Path) -> RunOutcome:
    return RunView.load(path).outcome()
