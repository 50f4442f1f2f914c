"""The recorder never destroys what the quota allows and never stops silently (issue 12).

Reproduced from the attack: on a disk below the free-space floor (though within the
quota) the console deleted every recording and then did not record anyway; after a
write error or running out of file descriptors, recording stopped for good and later
runs started unrecorded without a word.
"""

from __future__ import annotations

import os
import resource
import shutil
import time
from pathlib import Path
from typing import Any

import pytest
from mcap.writer import Writer
from runtime_testkit import FakePipeline, FakeWorld, escooter_config, fake_drivers, wait_until

from core.messages import SupervisorState
from core.runtime.api import Refused
from core.runtime.loop import SteppedClock
from core.runtime.recorder import has_footer
from core.runtime.runtime import Runtime

S = SupervisorState


def _old_run(directory: Path, name: str, size: int) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"{name}.mcap"
    with path.open("wb") as f:
        w = Writer(f)
        w.start()
        w.add_attachment(0, 0, "pad", "application/octet-stream", os.urandom(size))
        w.finish()
    return path


def console(tmp: Path, **kw: Any) -> tuple[Runtime, FakeWorld]:
    cfg = kw.pop("config", None) or escooter_config()
    world = FakeWorld()
    clock = SteppedClock()
    world.clock = clock
    rt = Runtime(cfg, data_dir=tmp, drivers=fake_drivers(world), pipeline=FakePipeline(cfg, world),
                 isolation="thread", clock=clock, fsync=False, **kw)
    rt.start()
    wait_until(lambda: rt.bus.latest("/estimate") is not None)
    return rt, world


def _reasons(rt: Runtime) -> list[str]:
    return [e.reason for e in rt.events(1000)]


def test_below_the_free_space_floor_nothing_is_deleted_and_start_warns(tmp_path: Path) -> None:
    runs = [_old_run(tmp_path, f"old{i}", 50_000) for i in range(4)]
    floor = shutil.disk_usage(tmp_path).free * 2  # the disk is "full" by the floor, the quota is far
    rt, _ = console(tmp_path, min_free_bytes=floor)
    try:
        assert all(p.exists() for p in runs)  # deleted all 26 before
        st = rt.status()
        assert st.recording is False and st.recording_problem is not None and "floor" in st.recording_problem
        assert any("below the floor" in r for r in _reasons(rt))
        rt.start_run(1.0)
        wait_until(lambda: any("this run is not being recorded" in r for r in _reasons(rt)), what="the warning")
        assert rt.status().state == S.RUNNING
    finally:
        rt.stop()


def test_start_refuses_an_unrecorded_run_when_configured(tmp_path: Path) -> None:
    cfg = escooter_config(start_requires_recording=True)
    rt, _ = console(tmp_path, config=cfg, min_free_bytes=shutil.disk_usage(tmp_path).free * 2)
    try:
        with pytest.raises(Refused, match=r"would not be recorded: .*floor.*start_requires_recording"):
            rt.start_run(1.0)
        assert rt.status().state == S.READY
    finally:
        rt.stop()


def test_after_a_write_error_the_next_run_is_recorded_again(tmp_path: Path) -> None:
    rt, _ = console(tmp_path, min_free_bytes=0)
    try:
        rt.start_run(1.0)
        rec = rt.recorder
        assert rec is not None
        wait_until(lambda: rec.path in rec.run_paths, what="the run's file")
        assert rt.status().recording
        # the file's descriptor goes bad under the writer (as a disk error would): the next
        # flush fails and recording stops, with an event and the status flag
        assert rec._file is not None
        os.close(rec._file.fileno())
        wait_until(lambda: rec.failed is not None, what="the write error")
        assert not rt.status().recording and rt.status().recording_problem
        assert any("recording stopped" in r for r in _reasons(rt))
        rt.stop_run()
        rt.wait_for_state(S.READY)
        # the next run: a new file, recorded to its end
        rt.start_run(1.0)
        wait_until(lambda: rec.failed is None and len(rec.run_paths) == 2, what="recording resumed")
        assert rt.status().recording and rt.status().recording_problem is None
        assert any("recording resumed for this run" in r for r in _reasons(rt))
        rt.stop_run()
        rt.wait_for_state(S.READY)
    finally:
        rt.stop()
    assert has_footer(rec.run_paths[-1])


def test_out_of_file_descriptors_one_run_is_unrecorded_and_said_so_the_next_is_recorded(tmp_path: Path) -> None:
    rt, _ = console(tmp_path, min_free_bytes=0)
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    rec = rt.recorder
    assert rec is not None
    hog: list[int] = []
    try:
        highest = max(int(fd) for fd in os.listdir("/proc/self/fd"))
        resource.setrlimit(resource.RLIMIT_NOFILE, (highest + 16, hard))
        try:
            while True:  # every descriptor taken, as by the attack's 1100 idle connections
                hog.append(os.open(os.devnull, os.O_RDONLY))
        except OSError:
            pass
        try:
            rt.start_run(1.0)
            wait_until(lambda: rec.failed is not None, what="the recorder to run out of descriptors")
        finally:
            for fd in hog:
                os.close(fd)
            resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))
        assert "Too many open files" in (rec.failed or "")
        assert not rt.status().recording
        rt.stop_run()
        rt.wait_for_state(S.READY)
        time.sleep(0.05)
        rt.start_run(1.0)
        wait_until(lambda: rec.failed is None and rt.status().recording, what="recording resumed")
        rt.stop_run()
        rt.wait_for_state(S.READY)
    finally:
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))
        rt.stop()
