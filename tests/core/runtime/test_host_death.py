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
        killed = time.monotonic()
        host.send_signal(signal.SIGKILL)
        host.wait()
        reaped = time.monotonic()  # the host is gone, its pipes closed
    wait_until(lambda: not _alive(loop_pid), timeout_s=30, what="the orphaned loop process to exit")
    entries = [(float(t), what) for t, what in (ln.split(" ", 1) for ln in log.read_text().splitlines())]
    before = [what for t, what in entries if t < killed]
    assert any(w.startswith("write current") for w in before)
    # The loop can act on the host's death from the moment the host's pipes close, which is
    # while the host exits (between ``killed`` and ``reaped``): from its first release on,
    # no more powered commands, and none at all once the host was reaped.
    releases = [i for i, (_, what) in enumerate(entries) if what.startswith("write release")]
    assert releases, "the loop never released the drive after its host died"
    after = [what for _, what in entries[releases[0]:]]
    assert not any(w.startswith("write current") for w in after), after[:5]
    assert "deactivate" in after
    late = [what for t, what in entries if t > reaped and what.startswith("write current")]
    assert not late, f"powered commands after the host was reaped: {late[:5]}"
    # the release is the loop's answer to the death, not the end of a stop it began before
    assert entries[releases[0]][0] > killed, "the drive was released before the host was killed"
