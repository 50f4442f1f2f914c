"""The stat line of every process in /proc, for tests that look at process trees and CPU time."""

from __future__ import annotations

from pathlib import Path


def proc_stats() -> dict[int, str]:
    """pid -> the text of /proc/<pid>/stat, for every process still there while it is read."""
    out: dict[int, str] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            out[int(entry.name)] = (entry / "stat").read_text()
        except OSError:
            continue
    return out
