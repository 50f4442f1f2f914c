"""The loop process dies with its host: SIGKILL the host mid-run and the loop cuts drive power and exits.

Before: the orphaned loop began a category 1 stop (braking under power) that nobody was
left to watch; with a stop that never reaches standstill it kept commanding the drive.
Now: the first thing it writes to the drive after its host died is the release.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from runtime_testkit import wait_until

HELPER = Path(__file__).with_name("host_death_helper.py")
REPO = Path(__file__).resolve().parents[3]


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as f:
            return f.read().split(") ", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, IndexError):
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="needs Linux (/proc, prctl)")
def test_sigkill_of_the_host_cuts_the_drive_at_once_and_the_loop_exits(tmp_path: Path) -> None:
    log = tmp_path / "drive.log"
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), str(HELPER.parent), env.get("PYTHONPATH", "")])
    host = subprocess.Popen([sys.executable, str(HELPER), str(tmp_path / "data"), str(log)],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=env, text=True)
    try:
        assert host.stdout is not None
        line = host.stdout.readline()
        assert line.startswith("RUNNING "), line
        loop_pid = int(line.split()[1])
        wait_until(lambda: log.exists() and log.read_text().count("write current") > 20, timeout_s=30,
                   what="the run to command the drive")
    finally:
        kill_t = time.monotonic()
        host.send_signal(signal.SIGKILL)
        host.wait()
    wait_until(lambda: not _alive(loop_pid), timeout_s=30, what="the orphaned loop process to exit")
    entries = [(int(ppid), float(t), what) for ppid, t, what in
               (ln.split(" ", 2) for ln in log.read_text().splitlines())]
    assert any(what.startswith("write current") for ppid, _, what in entries if ppid == host.pid)
    # once re-parented: no powered command at all
    orphaned = [what for ppid, _, what in entries if ppid != host.pid]
    assert not any(w.startswith("write current") for w in orphaned), orphaned[:5]
    # after the kill: the release, then no powered command, then the drive deactivated. The
    # loop may notice before it is re-parented (its telemetry pipe's EPIPE), so the release
    # can still carry the dead host's pid: the kill time, not the pid, says what came after.
    after = [what for _, t, what in entries if t >= kill_t]
    released = next((i for i, w in enumerate(after) if w.startswith("write release")), None)
    assert released is not None, f"the loop never released the drive after its host died: {after[-4:]}"
    assert not any(w.startswith("write current") for w in after[released:]), after[released:][:5]
    assert "deactivate" in after[released:]
