"""Heavy jobs off the server's real-time path (issue 12, Load): worker processes, SCHED_OTHER, bounds, crashes.

The pool's own rules with standard-library functions as jobs (they travel by name, as
the routes' jobs do), then the routes: an import runs in a worker at SCHED_OTHER while
the server's threads are real-time, a killed worker is a 500 naming it with nothing
kept, and a third job at once is a 429.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import anyio
import pytest
from server_testkit import REPO, Served, zip_of

from server.app import raise_server_priority
from server.jobs import JobError, JobPool

SESSION = "autobike-sessions/red-bike-2023-06-02-105059"


def _policy(pid: int) -> int:
    return os.sched_getscheduler(pid)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def _gone_within(pid: int, seconds: float) -> bool:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if not _alive(pid):
            return True
        time.sleep(0.02)
    return False


@contextlib.contextmanager
def real_time_threads() -> Iterator[bool]:
    """Every thread of this process at SCHED_RR, as ``serve`` puts the server (``raise_server_priority``);
    back to SCHED_OTHER afterwards, threads started meanwhile too. Yields whether SCHED_RR took."""
    said = raise_server_priority("SCHED_FIFO 10")
    try:
        yield said.startswith("server priority: SCHED_RR")
    finally:
        for task in Path("/proc/self/task").iterdir():
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.sched_setscheduler(int(task.name), os.SCHED_OTHER, os.sched_param(0))
                os.setpriority(os.PRIO_PROCESS, int(task.name), 0)


@pytest.fixture
def pool() -> Iterator[JobPool]:
    p = JobPool(slots=2)
    yield p
    p.close()


def run(pool: JobPool, fn: Any, *args: Any, timeout_s: float = 30.0, request: Any = None) -> Any:
    async def go() -> Any:
        return await pool.run("the test job", fn, *args, timeout_s=timeout_s, request=request)

    return anyio.run(go)


# --------------------------------------------------------------------------- the pool


def test_a_job_runs_in_another_process_at_normal_priority_while_the_server_is_real_time(pool: JobPool) -> None:
    with real_time_threads() as rt:
        if rt:
            assert _policy(0) == os.SCHED_RR  # the caller is real-time, as the served threads are
        try:  # and at nice -10, as a server whose SCHED_RR was refused falls back to
            for task in Path("/proc/self/task").iterdir():
                os.setpriority(os.PRIO_PROCESS, int(task.name), -10)
            raised = True
        except PermissionError:
            raised = False
        pid = run(pool, os.getpid)
        policy = run(pool, os.sched_getscheduler, 0)
        nice = run(pool, os.getpriority, os.PRIO_PROCESS, 0)
    assert pid != os.getpid()
    assert policy == os.SCHED_OTHER
    assert nice >= 0
    assert run(pool, os.getpid) == pid  # the worker stays for the next job
    print(f"server threads SCHED_RR: {rt}, nice -10: {raised}; job pid {pid} (server {os.getpid()}), "
          f"policy {policy}, nice {nice}")


def test_the_jobs_errors_come_back_as_themselves(pool: JobPool) -> None:
    from core.autobike.errors import AutobikeFileError
    from server.autobike_jobs import check_trajectory

    with pytest.raises(AutobikeFileError) as caught:
        run(pool, check_trajectory, b"0,0,0,2\n1,0,0,2\n2,zero,0,2\n", "t.csv")
    assert caught.value.source == "t.csv"
    assert any("row 3" in p for p in caught.value.problems), caught.value.problems
    with pytest.raises(ValueError, match="invalid literal"):
        run(pool, int, "x")
    with pytest.raises(JobError, match="the job cannot be sent to a worker"):  # a lambda has no name to travel by
        run(pool, lambda: 1)
    assert len({run(pool, os.getpid) for _ in range(3)}) == 1  # and no worker was lost on the way


def test_a_worker_that_dies_is_a_500_naming_it_and_the_next_job_gets_a_fresh_one(pool: JobPool) -> None:
    first = run(pool, os.getpid)
    with pytest.raises(JobError) as caught:
        run(pool, os.abort)
    assert caught.value.status_code == 500
    assert f"worker process {first} ended unexpectedly (killed by SIGABRT)" in caught.value.detail
    assert "the test job failed" in caught.value.detail
    assert not _alive(first)
    second = run(pool, os.getpid)
    assert second != first and _alive(second)


def test_a_job_past_its_time_limit_is_ended(pool: JobPool) -> None:
    pid = run(pool, os.getpid)
    t0 = time.monotonic()
    with pytest.raises(JobError) as caught:
        run(pool, time.sleep, 30, timeout_s=0.5)
    took = time.monotonic() - t0
    assert caught.value.status_code == 504
    assert "took longer than 0.5 s and was ended" in caught.value.detail and str(pid) in caught.value.detail
    assert _gone_within(pid, 5.0)
    assert took < 20, f"the request was not ended: it took {took:.1f} s"
    assert run(pool, os.getpid) != pid


class GoneClient:
    """A request whose client leaves after ``after_s``."""

    def __init__(self, after_s: float) -> None:
        self.t_gone = time.monotonic() + after_s

    async def is_disconnected(self) -> bool:
        return time.monotonic() >= self.t_gone


def test_a_job_whose_client_went_away_is_ended(pool: JobPool) -> None:
    pid = run(pool, os.getpid)
    with pytest.raises(JobError) as caught:
        run(pool, time.sleep, 30, request=GoneClient(0.5))
    assert caught.value.status_code == 400 and "the client went away" in caught.value.detail
    assert _gone_within(pid, 5.0)
    assert pool.running() == []


def test_at_most_slots_jobs_at_once_the_next_is_429(pool: JobPool) -> None:
    outcomes: list[str] = []

    async def three() -> None:
        async def one(i: int) -> None:
            try:
                await pool.run(f"job {i}", time.sleep, 2.0, timeout_s=30)
                outcomes.append("done")
            except JobError as exc:
                outcomes.append(f"{exc.status_code} {exc.detail} {exc.headers}")

        async with anyio.create_task_group() as tg:
            tg.start_soon(one, 1)
            tg.start_soon(one, 2)
            while len(pool.running()) < 2:
                await anyio.sleep(0.01)
            tg.start_soon(one, 3)

    anyio.run(three)
    refused = [o for o in outcomes if o.startswith("429")]
    assert outcomes.count("done") == 2 and len(refused) == 1, outcomes
    assert "job 3 refused: 2 heavy jobs are running (job 1" in refused[0] and "Retry-After" in refused[0]
    assert run(pool, os.getpid) > 0  # the slots are free again


def test_closing_the_pool_ends_a_running_job(pool: JobPool) -> None:
    def close_soon() -> None:
        while not pool.running() or pool.running()[0].pid is None:
            time.sleep(0.01)
        pool.close()

    threading.Thread(target=close_soon, daemon=True).start()
    with pytest.raises(JobError) as caught:
        run(pool, time.sleep, 30)
    assert caught.value.status_code == 503 and "shutting down" in caught.value.detail
    with pytest.raises(JobError) as again:
        run(pool, os.getpid)
    assert again.value.status_code == 503


def test_an_idle_worker_is_ended_after_idle_s(pool: JobPool, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("server.jobs.IDLE_S", 0.4)
    first = run(pool, os.getpid)
    assert _gone_within(first, 10.0), "the idle worker was not ended"
    assert run(pool, os.getpid) != first


def test_a_worker_dies_with_its_server() -> None:
    """SIGKILL of the server mid-job: its worker exits at once (the pipe only the server held)."""
    script = (
        "import anyio, os, time\n"
        "from server.jobs import JobPool\n"
        "pool = JobPool()\n"
        "async def main():\n"
        "    print(await pool.run('pid', os.getpid, timeout_s=30), flush=True)\n"
        "    await pool.run('sleep', time.sleep, 60, timeout_s=120)\n"
        "anyio.run(main)\n"
    )
    host = subprocess.Popen([sys.executable, "-c", script], cwd=REPO, stdout=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        assert host.stdout is not None
        worker = int(host.stdout.readline())
        time.sleep(0.3)  # the sleep job is on its way
        assert _alive(worker)
        host.kill()
        host.wait(10)
        assert _gone_within(worker, 5.0), f"worker {worker} outlived its server"
    finally:
        host.kill()
        host.wait(10)


# --------------------------------------------------------------------------- the routes


def _red_bike_zip(shared_reference: Path) -> bytes:
    folder = shared_reference / SESSION
    return zip_of({f"red-bike/{p.name}": p.read_bytes() for p in folder.iterdir()})


def _post_in_thread(served: Served, url: str, body: bytes) -> tuple[threading.Thread, dict[str, Any]]:
    answer: dict[str, Any] = {}

    def post() -> None:
        r = served.client.post(url, content=body, headers=served.op())
        answer["status"], answer["json"] = r.status_code, r.json()

    t = threading.Thread(target=post, daemon=True)
    t.start()
    return t, answer


def _job_pid(served: Served, within_s: float = 30.0) -> int:
    pool: JobPool = served.client.app.state.jobs  # type: ignore[attr-defined]
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        running = pool.running()
        if running and running[0].pid is not None:
            return running[0].pid
        time.sleep(0.005)
    raise AssertionError("no job started")


@pytest.mark.reference
def test_an_import_runs_in_a_worker_at_sched_other_and_a_killed_worker_is_a_500_keeping_nothing(
    served: Served, shared_reference: Path
) -> None:
    blob = _red_bike_zip(shared_reference)
    runs_before = sorted(p.name for p in served.settings.runs_dir.iterdir())
    with real_time_threads():
        t, answer = _post_in_thread(served, "/api/runs/import?filename=red-bike.zip", blob)
        pid = _job_pid(served)
        policy = _policy(pid)
        os.kill(pid, signal.SIGKILL)
        t.join(60)
    assert pid != os.getpid() and policy == os.SCHED_OTHER
    assert answer["status"] == 500, answer
    assert f"the log import failed: its worker process {pid} ended unexpectedly (killed by SIGKILL)" in \
        answer["json"]["detail"]
    assert sorted(p.name for p in served.settings.runs_dir.iterdir()) == runs_before  # nothing kept
    assert not list(served.settings.data_dir.glob(".job-*"))  # the work directory is gone
    # the next import gets a fresh worker and works
    r = served.client.post("/api/runs/import?filename=red-bike.zip", content=blob, headers=served.op())
    assert r.status_code == 200, r.text
    assert (served.settings.runs_dir / f"{r.json()['run']}.mcap").is_file()
    assert not list(served.settings.data_dir.glob(".job-*"))


def test_a_third_heavy_request_at_once_is_429_and_names_the_running_jobs(served: Served) -> None:
    pool: JobPool = served.client.app.state.jobs  # type: ignore[attr-defined]
    holders = [threading.Thread(target=run, args=(pool, time.sleep, 3.0), daemon=True) for _ in range(2)]
    for h in holders:
        h.start()
    deadline = time.monotonic() + 30
    while len(pool.running()) < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    csv = b"0,0,0,2\n1,0,0,2\n2,0,0,2\n"
    r = served.client.post("/api/trajectories?name=t.csv", content=csv, headers=served.op())
    assert r.status_code == 429, r.text
    assert r.headers["retry-after"] == "5"
    assert "the trajectory check refused: 2 heavy jobs are running" in r.json()["detail"]
    assert not (served.settings.data_dir / "trajectories").exists()  # nothing stored
    for h in holders:
        h.join(30)
    r = served.client.post("/api/trajectories?name=t.csv", content=csv, headers=served.op())
    assert r.status_code == 200, r.text
