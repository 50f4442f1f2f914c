"""The pre-start checklist: the supervisor's start problems grouped by what each one checks.

``Supervisor.start_problems`` decides whether a run may start; this module only sorts its
sentences into the named checks the panel lists (calibration, sensor freshness, tilt and
steer within the start limits, control, heartbeat, e-stop, drivers, battery, ...), so an
operator sees every blocker at once and why. A check no problem names passes; a check the
supervisor does not make at all (``battery`` until the drive-health monitor reports one)
is "unchecked", never a made-up pass.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

from pydantic import BaseModel, ConfigDict

#: id -> label, in the order the panel lists them.
START_CHECKS: tuple[tuple[str, str], ...] = (
    ("calibration", "Gyro calibration"),
    ("sensors", "Sensors fresh"),
    ("tilt", "Tilt within the start limit"),
    ("steer", "Steer within the start limit"),
    ("control", "Operator holds control"),
    ("heartbeat", "Operator heartbeat"),
    ("estop", "E-stop released"),
    ("drivers", "Drivers healthy"),
    ("battery", "Battery above its minimum"),
    ("gnss", "GNSS fix (path controller)"),
    ("speed", "Speed within the limits"),
    ("state", "Supervisor ready"),
)

#: Checks the supervisor may not make in every build: without a sentence about them they
#: are "unchecked" rather than passed.
OPTIONAL_CHECKS = frozenset({"battery"})

CheckState = Literal["pass", "fail", "unchecked"]


class StartCheck(BaseModel):
    """One line of the pre-start checklist."""

    model_config = ConfigDict(frozen=True)

    id: str
    label: str
    state: CheckState
    why: str


def check_of(problem: str) -> str:
    """The check id a supervisor start problem belongs to (its wording in core/runtime/supervisor.py)."""
    p = problem.lower()
    if "calibration" in p:
        return "calibration"
    if "e-stop" in p:
        return "estop"
    if "battery" in p or "voltage" in p:
        return "battery"
    if "driver" in p or "activate" in p:
        return "drivers"
    if "stale" in p or "no state estimate" in p:
        return "sensors"
    if "gnss" in p:
        return "gnss"
    if "|roll|" in p or "|pitch|" in p:
        return "tilt"
    if "|steer|" in p:
        return "steer"
    if "heartbeat" in p:
        return "heartbeat"
    if "operator" in p and "control" in p:
        return "control"
    if p.startswith("speed"):
        return "speed"
    return "state"


def start_checks(problems: Sequence[str], *, gnss_needed: bool = True) -> list[StartCheck]:
    """The checklist for the supervisor's current ``problems`` (empty: every check passes)."""
    by_check: dict[str, list[str]] = {}
    for problem in problems:
        by_check.setdefault(check_of(problem), []).append(problem)
    out: list[StartCheck] = []
    for cid, label in START_CHECKS:
        found = by_check.get(cid)
        if found:
            out.append(StartCheck(id=cid, label=label, state="fail", why="; ".join(found)))
        elif cid in OPTIONAL_CHECKS:
            out.append(StartCheck(id=cid, label=label, state="unchecked",
                                  why="the supervisor makes no such start check in this build"))
        elif cid == "gnss" and not gnss_needed:
            out.append(StartCheck(id=cid, label=label, state="pass", why="not needed by this controller"))
        else:
            out.append(StartCheck(id=cid, label=label, state="pass", why="ok"))
    return out
