"""The loop process dies with its host: SIGKILL the host mid-run and the loop cuts drive power and exits.

Before: the orphaned loop began a category 1 stop (braking under power) that nobody was
left to watch; with a stop that never reaches standstill it kept commanding the drive.
Now: the first thing it writes to the drive after its parent changed is the release.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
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
        host.send_signal(signal.SIGKILL)
        host.wait()
    wait_until(lambda: not _alive(loop_pid), timeout_s=30, what="the orphaned loop process to exit")
    entries = [ln.split(" ", 1) for ln in log.read_text().splitlines()]
    before = [what for ppid, what in entries if int(ppid) == host.pid]
    after = [what for ppid, what in entries if int(ppid) != host.pid]
    assert any(w.startswith("write current") for w in before)
    # after the host died: no more powered commands, the drive released and deactivated
    assert after, "the loop wrote nothing after its host died: the drive was never released"
    assert not any(w.startswith("write current") for w in after), after[:5]
    assert after[0].startswith("write release") and "deactivate" in after
