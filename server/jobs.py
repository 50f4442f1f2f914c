"""Heavy requests (log import and replay, import previews, trajectory checks) in worker processes at normal priority.

Why: ``serve`` runs every server thread at SCHED_RR (``server.app.SERVER_RT_PRIORITY``)
so that heartbeats and e-stops are read ahead of every other process. A CPU-bound job on
the server's thread pool would then run at real-time priority for seconds, and hold the
interpreter lock against the event loop that reads those heartbeats and e-stops (a 5 ms
switch interval at each hand-over). In a process of its own, at SCHED_OTHER, it shares
neither: the server's threads preempt it, and its interpreter is its own.

``JobPool.run(label, fn, *args, timeout_s=, request=)`` runs ``fn(*args)`` (a module-level
function: it travels by name) in a worker (``server.job_worker``) and returns its result;
an exception the job raises is raised again here, as the same type with the same
attributes (``AutobikeFileError.problems``, ``ConfigError.problems``), so the routes map
errors exactly as before. What the pool adds, each an ``HTTPException`` with its reason:

- 429 when ``slots`` jobs are running already (``Retry-After``): a script cannot fill the
  machine with imports;
- 504 when the job runs past ``timeout_s``: its worker is killed;
- 500 when the worker dies mid-job (a crash, the kernel's OOM killer), naming its pid and
  how it ended; the next job starts a fresh worker;
- 400 when the client went away before the answer: the job is not left running, its
  worker is killed;
- 503 once the pool is closed (the server is stopping) or when no worker can be started.

Workers start on first use (``os.posix_spawn`` with the SCHED_OTHER scheduler attribute:
not one instruction at real-time priority) and stay for the next job, until ``IDLE_S``
without one; each dies with the server (a pipe only the server holds open), mid-job too.
``close()`` ends them all.

``isolation="thread"`` runs the job on the server's own thread pool instead, as before
this module: for ``bench/bench_heavy.py``'s comparison only (no kill on time-out or
disconnect there, since a thread cannot be killed). ``SCOOTERDECK_JOB_ISOLATION`` picks it
for a served app.
"""

from __future__ import annotations

import contextlib
import fcntl
import itertools
import logging
import os
import pickle
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any, Literal, TypeVar

import anyio
from fastapi import HTTPException
from starlette.requests import Request

log = logging.getLogger(__name__)

T = TypeVar("T")
Isolation = Literal["process", "thread"]

#: Heavy jobs at once, of every kind together (2 cores: the loop and the server need the rest).
HEAVY_SLOTS = 2
#: How long a new worker may take to start and say it is ready (s).
START_TIMEOUT_S = 30.0
#: How often a waiting request looks whether its client is still there (s).
DISCONNECT_POLL_S = 0.25
#: An idle worker is ended after this long without a job (s): a worker that replayed a log
#: keeps its memory (~280 MB resident for the 46 s red-bike run), and a new one starts in
#: about a second. Back-to-back jobs find it still there.
IDLE_S = 60.0
ISOLATION_ENV = "SCOOTERDECK_JOB_ISOLATION"
_CHILD_CONN_FD = 3
_CHILD_HOST_FD = 4


class JobError(HTTPException):
    """A heavy job that did not give an answer; ``status_code`` and ``detail`` say why."""


def job_responses() -> dict[int | str, dict[str, Any]]:
    """The answers ``JobPool.run`` adds to a route, for its OpenAPI ``responses``."""
    from server.models import ErrorResponse

    text = {
        429: "Too many heavy jobs at once: try again when one has ended (Retry-After)",
        500: "The job's worker process died (the reason names it); nothing of the job was kept",
        503: "The server is shutting down, or no worker process could be started",
        504: "The job ran past its time limit and was ended; nothing of it was kept",
    }
    return {c: {"model": ErrorResponse, "description": t} for c, t in text.items()}


@dataclass(eq=False)
class _Worker:
    pid: int
    conn: Connection
    host_w: int  # the write end of the pipe whose end-of-file ends the worker
    policy: int
    nice: int
    jobs: int = 0
    idle_since: float = field(default_factory=time.monotonic)


@dataclass
class RunningJob:
    """A job in progress, as ``JobPool.running()`` lists it."""

    label: str
    started: float  # time.monotonic()
    pid: int | None = None  # the worker's (None while it starts, or in thread isolation: this process)


@dataclass
class _Job:
    label: str
    started: float = field(default_factory=time.monotonic)
    worker: _Worker | None = None
    abandoned: bool = False  # set (under the pool's lock) once the request stopped waiting


def _how_it_ended(pid: int) -> str:
    """Reap ``pid``; how it ended, in words (waits at most 2 s, then kills it)."""
    deadline = time.monotonic() + 2.0
    while True:
        try:
            done, status = os.waitpid(pid, os.WNOHANG)
        except ChildProcessError:
            return "already reaped"
        if done:
            code = os.waitstatus_to_exitcode(status)
            if code < 0:
                try:
                    name = signal.Signals(-code).name
                except ValueError:
                    name = f"signal {-code}"
                return f"killed by {name}"
            return f"exit code {code}"
        if time.monotonic() > deadline:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
            deadline = time.monotonic() + 2.0
        time.sleep(0.01)


def _rebuild(blob: bytes | None, name: str, text: str) -> BaseException:
    """The job's exception, rebuilt from ``server.job_worker.describe_error``'s data."""
    if blob is not None:
        try:
            cls, args, attrs = pickle.loads(blob)
            if isinstance(cls, type) and issubclass(cls, Exception):
                exc: BaseException = cls.__new__(cls)
                exc.args = args
                exc.__dict__.update(attrs)
                exc.add_note(f"raised in a job worker process:\n{text}")
                return exc
        except Exception:  # a type this process cannot import: say what it was
            pass
    last = text.strip().splitlines()[-1] if text.strip() else name
    return JobError(500, detail=f"the job failed: {last}")


class JobPool:
    """At most ``slots`` heavy jobs at once, each in a worker process at SCHED_OTHER."""

    def __init__(self, slots: int = HEAVY_SLOTS, isolation: Isolation | None = None) -> None:
        if slots < 1:
            raise ValueError(f"slots must be at least 1, not {slots}")
        chosen = isolation or os.environ.get(ISOLATION_ENV, "process")
        if chosen not in ("process", "thread"):
            raise ValueError(f"{ISOLATION_ENV} must be 'process' or 'thread', not {chosen!r}")
        self.slots = slots
        self.isolation: Isolation = "thread" if chosen == "thread" else "process"
        self._lock = threading.Lock()
        self._idle: list[_Worker] = []
        self._jobs: dict[int, _Job] = {}
        self._ids = itertools.count(1)
        self._closed = False
        self._closing = threading.Event()
        self._reaper: threading.Thread | None = None

    # ------------------------------------------------------------------ public

    def running(self) -> list[RunningJob]:
        """The jobs in progress, oldest first."""
        with self._lock:
            return [RunningJob(j.label, j.started, j.worker.pid if j.worker else None) for j in self._jobs.values()]

    async def run(self, label: str, fn: Callable[..., T], *args: Any, timeout_s: float,
                  request: Request | None = None) -> T:
        """``fn(*args)`` in a worker process; its result, or its exception raised again here.

        ``label`` names the job in every refusal ("the log import"); ``timeout_s`` bounds it;
        with ``request`` the job is ended when that request's client goes away.
        """
        job_id, job = self._reserve(label)
        try:
            if self.isolation == "thread":
                return await anyio.to_thread.run_sync(fn, *args)
            reply = await self._wait(job, lambda: self._exchange(job, fn, args, timeout_s), request)
        finally:
            with self._lock:
                self._jobs.pop(job_id, None)
        kind = reply[0]
        if kind == "ok":
            result: T = reply[1]
            return result
        if kind == "raised":
            raise _rebuild(reply[1], reply[2], reply[3])
        pid = job.worker.pid if job.worker else None
        if kind == "timeout":
            raise JobError(504, detail=f"{label} took longer than {timeout_s:g} s and was ended (its worker "
                                       f"process {pid} was killed); nothing of it was kept")
        if kind == "nostart":
            raise JobError(503, detail=f"{label} could not start: {reply[1]}")
        if self._closed:
            raise JobError(503, detail=f"{label} was ended: the server is shutting down")
        raise JobError(500, detail=f"{label} failed: its worker process {pid} ended unexpectedly ({reply[1]}); "
                                   "nothing of it was kept, and the next job starts a fresh worker")

    def close(self) -> None:
        """End every worker (a running job's too) and refuse new jobs (503)."""
        self._closing.set()
        with self._lock:
            self._closed = True
            idle, self._idle = self._idle, []
            busy = [j.worker for j in self._jobs.values() if j.worker is not None]
        for w in busy:
            self._kill(w)  # their threads bury them
        for w in idle:
            self._bury(w)  # the end of its connection ends an idle worker

    # ------------------------------------------------------------------ slots

    def _reserve(self, label: str) -> tuple[int, _Job]:
        with self._lock:
            if self._closed:
                raise JobError(503, detail=f"{label} refused: the server is shutting down")
            if len(self._jobs) >= self.slots:
                now = time.monotonic()
                shown = ", ".join(f"{j.label} ({now - j.started:.0f} s)" for j in self._jobs.values())
                raise JobError(
                    429,
                    detail=f"{label} refused: {len(self._jobs)} heavy jobs are running ({shown}) and at most "
                           f"{self.slots} run at once; try again when one has ended",
                    headers={"Retry-After": "5"},
                )
            job_id = next(self._ids)
            job = _Job(label)
            self._jobs[job_id] = job
            return job_id, job

    async def _wait(self, job: _Job, work: Callable[[], tuple[Any, ...]], request: Request | None
                    ) -> tuple[Any, ...]:
        """``work()`` on a thread, given up (and its worker killed) when the client leaves or we are cancelled."""
        reply: tuple[Any, ...] | None = None
        gone = False
        try:
            async with anyio.create_task_group() as tg:
                async def exchange() -> None:
                    nonlocal reply
                    reply = await anyio.to_thread.run_sync(work, abandon_on_cancel=True)
                    tg.cancel_scope.cancel()

                async def watch() -> None:
                    nonlocal gone
                    assert request is not None
                    while not await request.is_disconnected():
                        await anyio.sleep(DISCONNECT_POLL_S)
                    gone = True
                    tg.cancel_scope.cancel()

                tg.start_soon(exchange)
                if request is not None:
                    tg.start_soon(watch)
        finally:
            if reply is None:
                self._abandon(job)
        if reply is None:
            assert gone
            raise JobError(400, detail=f"{job.label} was ended: the client went away before the answer")
        return reply

    # ------------------------------------------------------------------ one job on a thread

    def _exchange(self, job: _Job, fn: Callable[..., Any], args: tuple[Any, ...], timeout_s: float
                  ) -> tuple[Any, ...]:
        """Send the job, wait for its answer. This thread owns the worker until it gives it back or buries it."""
        try:
            message = pickle.dumps((fn, args), protocol=pickle.HIGHEST_PROTOCOL)
        except Exception as exc:  # a programming error: say it as the job's own would be said
            return ("raised", None, type(exc).__name__, f"the job cannot be sent to a worker: {exc}")
        try:
            worker = self._take_worker()
        except OSError as exc:
            return ("nostart", f"no worker process: {exc.strerror or exc}")
        except RuntimeError as exc:
            return ("nostart", str(exc))
        with self._lock:
            abandoned = job.abandoned
            job.worker = None if abandoned else worker
        if abandoned:  # the request stopped waiting before the job was sent: the worker is still good
            self._give_back(worker)
            return ("died", "ended before it began")
        try:
            worker.conn.send_bytes(message)
            del message
            if not worker.conn.poll(timeout_s):
                self._kill(worker)
                self._bury(worker)
                return ("timeout",)
            answer = worker.conn.recv_bytes()
        except (EOFError, OSError):  # the worker died (or was killed: the request stopped waiting)
            return ("died", self._bury(worker))
        with self._lock:
            job.worker = None  # back to the pool: nobody may kill it for this job any more
        worker.jobs += 1
        self._give_back(worker)
        try:
            reply: tuple[Any, ...] = pickle.loads(answer)
        except Exception as exc:
            return ("raised", None, type(exc).__name__, f"the job's answer cannot be read here: {exc}")
        return reply

    def _abandon(self, job: _Job) -> None:
        with self._lock:
            job.abandoned = True
            worker = job.worker
        if worker is not None:
            self._kill(worker)  # its thread sees the end of the connection and buries it

    # ------------------------------------------------------------------ workers

    def _take_worker(self) -> _Worker:
        while True:
            with self._lock:
                worker = self._idle.pop() if self._idle else None
            if worker is None:
                return self._spawn()
            if self._alive(worker):
                return worker
            self._bury(worker)

    def _give_back(self, worker: _Worker) -> None:
        with self._lock:
            if not self._closed:
                worker.idle_since = time.monotonic()
                self._idle.append(worker)
                if self._reaper is None:
                    self._reaper = threading.Thread(target=self._reap_idle, name="job-worker-reaper", daemon=True)
                    self._reaper.start()
                return
        self._bury(worker)

    def _reap_idle(self) -> None:
        """End the workers idle for ``IDLE_S`` (taking one from the idle list is under the lock: no race)."""
        while not self._closing.wait(min(IDLE_S / 4, 5.0)):
            now = time.monotonic()
            with self._lock:
                old = [w for w in self._idle if now - w.idle_since >= IDLE_S]
                self._idle = [w for w in self._idle if w not in old]
            for w in old:
                log.info("job worker %d ended after %.0f s idle", w.pid, now - w.idle_since)
                self._bury(w)

    @staticmethod
    def _alive(worker: _Worker) -> bool:
        try:
            done, _ = os.waitpid(worker.pid, os.WNOHANG)
        except ChildProcessError:
            return False
        return done == 0 and not worker.conn.poll(0)  # an idle worker says nothing unasked

    def _spawn(self) -> _Worker:
        parent, child = socket.socketpair()
        host_r, host_w = os.pipe()
        # High, close-on-exec copies, so that the two dup2 below cannot overwrite each other.
        sources = [fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, 10) for fd in (child.fileno(), host_r)]
        child.close()
        os.close(host_r)
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in sys.path if p)  # the job's modules, wherever they are
        try:
            pid = os.posix_spawn(
                sys.executable,
                [sys.executable, "-m", "server.job_worker", str(_CHILD_CONN_FD), str(_CHILD_HOST_FD)],
                env,
                file_actions=[(os.POSIX_SPAWN_DUP2, sources[0], _CHILD_CONN_FD),
                              (os.POSIX_SPAWN_DUP2, sources[1], _CHILD_HOST_FD)],
                setpgroup=0,  # not in the terminal's group: Ctrl-C is the server's to handle
                setsigmask=(),
                scheduler=(os.SCHED_OTHER, os.sched_param(0)),
            )
        except BaseException:
            parent.close()
            os.close(host_w)
            raise
        finally:
            for fd in sources:
                os.close(fd)
        conn = Connection(parent.detach())
        try:
            if not conn.poll(START_TIMEOUT_S):
                raise RuntimeError(f"its worker process {pid} did not start within {START_TIMEOUT_S:g} s")
            ready = conn.recv()
        except (EOFError, OSError):
            conn.close()
            os.close(host_w)
            raise RuntimeError(f"its worker process {pid} ended while starting ({_how_it_ended(pid)})") from None
        except RuntimeError:
            late = _Worker(pid, conn, host_w, -1, 0)
            self._kill(late)
            self._bury(late)
            raise
        _, _, policy, nice = ready
        log.info("job worker %d started (scheduling policy %d, nice %d)", pid, policy, nice)
        return _Worker(pid, conn, host_w, policy, nice)

    @staticmethod
    def _kill(worker: _Worker) -> None:
        """SIGKILL only: whichever thread owns the worker closes and reaps it."""
        with contextlib.suppress(ProcessLookupError):
            os.kill(worker.pid, signal.SIGKILL)

    @staticmethod
    def _bury(worker: _Worker) -> str:
        """Close our ends, reap the process; how it ended."""
        with contextlib.suppress(OSError):
            worker.conn.close()
        with contextlib.suppress(OSError):
            os.close(worker.host_w)
        return _how_it_ended(worker.pid)
