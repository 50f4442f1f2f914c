"""The process a heavy job runs in (``python -m server.job_worker CONN_FD HOST_FD``): normal priority, one job at once.

``server.jobs.JobPool`` starts it with ``os.posix_spawn`` at SCHED_OTHER (never at the
server's real-time level, not even while it starts) and it raises its own nice level to
at least ``JOB_NICE`` before anything else. It then answers jobs on the connection
``CONN_FD``: each message is a pickled ``(function, args)``; each answer is a pickled
``("ok", result)`` or ``("raised", error)`` (see ``describe_error``). It exits when the
connection closes, and at once (mid-job too) when the server goes away: ``HOST_FD`` is
the read end of a pipe only the server holds open, so it reads end-of-file then.

Only the standard library at the top: the job's own modules are imported when its first
message is unpickled, so a worker that checks a trajectory never pays for numpy's
control cycle.
"""

from __future__ import annotations

import os
import pickle
import sys
import threading
import traceback
from multiprocessing.connection import Connection
from typing import Any

#: The nice level a job runs at, at least (a server that fell back to nice -10 passes that on).
JOB_NICE = 0
#: Exit code when the server went away (the pipe on HOST_FD reached end-of-file).
EXIT_HOST_GONE = 3


def normal_priority() -> tuple[int, int]:
    """Make this process SCHED_OTHER at nice >= ``JOB_NICE``; (policy, nice) it then has."""
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):  # not Linux: nothing real-time to leave
        pass
    nice = os.getpriority(os.PRIO_PROCESS, 0)
    if nice < JOB_NICE:
        os.setpriority(os.PRIO_PROCESS, 0, JOB_NICE)  # raising one's own nice level needs no privilege
    return os.sched_getscheduler(0), os.getpriority(os.PRIO_PROCESS, 0)


def describe_error(exc: BaseException) -> tuple[bytes | None, str, str]:
    """An exception as plain data: (pickled (type, args, attributes) or None, type name, text + traceback).

    Pickling the exception itself is not enough: errors with their own ``__init__``
    (``AutobikeFileError(source, problems)``, ``ConfigError``) cannot be rebuilt from
    ``args``. Their attributes travel instead, and ``server.jobs`` sets them on a new
    instance, so the route sees the same error with the same fields as before.
    """
    name = f"{type(exc).__module__}.{type(exc).__qualname__}"
    text = "".join(traceback.format_exception(exc))
    try:
        blob: bytes | None = pickle.dumps((type(exc), exc.args, dict(vars(exc))), protocol=pickle.HIGHEST_PROTOCOL)
    except Exception:
        blob = None
    return blob, name, text


def run_one(message: bytes) -> bytes:
    """One job: its answer, pickled."""
    try:
        fn, args = pickle.loads(message)
        result: Any = fn(*args)
        try:
            return pickle.dumps(("ok", result), protocol=pickle.HIGHEST_PROTOCOL)
        except Exception as exc:
            raise TypeError(f"the job's result ({type(result).__name__}) cannot be sent back: {exc}") from None
    except Exception as exc:
        return pickle.dumps(("raised", *describe_error(exc)), protocol=pickle.HIGHEST_PROTOCOL)


def _exit_with_host(fd: int) -> None:
    try:
        os.read(fd, 1)  # only end-of-file ever comes: the server never writes
    finally:
        os._exit(EXIT_HOST_GONE)


def main(argv: list[str]) -> int:
    conn_fd, host_fd = (int(a) for a in argv)
    policy, nice = normal_priority()
    threading.Thread(target=_exit_with_host, args=(host_fd,), name="host-watch", daemon=True).start()
    conn = Connection(conn_fd)
    conn.send(("ready", os.getpid(), policy, nice))
    while True:
        try:
            message = conn.recv_bytes()
        except (EOFError, OSError):
            return 0
        conn.send_bytes(run_one(message))


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
