"""REST e-stop and heartbeat round trips while the server replays a log: jobs on its threads vs in a worker process.

Issue 12 (Load). ``serve`` runs the server's threads at SCHED_RR (real time, below the
loop). A CPU-bound request (an Autobike log import or replay) used to run on the
server's thread pool: at real-time priority, holding the interpreter lock against the
event loop that answers the e-stop and the heartbeats. ``server.jobs`` moves it to a
worker process at SCHED_OTHER. This bench measures both in one run, each against a real
``scooterdeck serve`` process (loop in its own process, simulated drivers) on loopback:

- ``thread``: ``SCOOTERDECK_JOB_ISOLATION=thread``, the jobs on the server's thread pool
  as before ``server.jobs`` (the baseline);
- ``process``: the shipped way, a worker process at normal priority.

In each, the probe (this process) sends a REST e-stop (``POST /api/estop``) and a REST
heartbeat (``POST /api/control/heartbeat``) every 20 ms and times each answer, first
with the server idle, then while one client replays the imported red-bike log
(``POST /api/runs/{name}/replay``) back to back. Figures are p50/p99/max and the p99 as
a ratio to the idle p99 of the same server; the replays finished show how the job itself
fared. The probe runs at SCHED_RR 1 where allowed (below the server's 5): on the field
the operator's client is another machine, so its own wait for a CPU here is not what is
measured. The two servers take turns (``BENCH_HEAVY_ROUNDS``, default 2), so a change of
the machine's load shows as a difference between rounds. ``BENCH_HEAVY_S`` sets the
seconds per condition (default 10). Needs the shared reference data (the red-bike
session); says so and stops without it.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import threading
import time
from pathlib import Path

import httpx

from bench.bench_server import TOKEN, ServerProcess, seed_calibrated

REPO = Path(__file__).resolve().parent.parent
SESSION = REPO.parent / "shared" / "reference" / "autobike-sessions" / "red-bike-2023-06-02-105059"
SECONDS = float(os.environ.get("BENCH_HEAVY_S", "10"))
ROUNDS = int(os.environ.get("BENCH_HEAVY_ROUNDS", "2"))
PROBE_RT_PRIORITY = 1
PROBE_PERIOD_S = 0.02


def pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, max(0, round(q / 100 * (len(ordered) - 1))))]


def jobs_server(data_dir: Path, isolation: str) -> ServerProcess:
    """``scooterdeck serve`` on a free loopback port with the jobs' isolation chosen, its output kept."""
    return ServerProcess(data_dir, env={"SCOOTERDECK_JOB_ISOLATION": isolation}, estop_port=False,
                         log=data_dir / "serve.log")


def job_workers(server_pid: int) -> list[str]:
    """The server's job worker processes with their scheduling: what the kernel says, not the server."""
    names = {os.SCHED_OTHER: "SCHED_OTHER", os.SCHED_RR: "SCHED_RR", os.SCHED_FIFO: "SCHED_FIFO"}
    out = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            cmd = (proc / "cmdline").read_bytes().split(b"\0")
            ppid = int((proc / "stat").read_text().rsplit(")", 1)[1].split()[1])
            if b"server.job_worker" not in cmd or ppid != server_pid:
                continue
            pid = int(proc.name)
            policy = names.get(os.sched_getscheduler(pid), "other policy")
            out.append(f"pid {pid}: {policy}, nice {os.getpriority(os.PRIO_PROCESS, pid)}")
        except (OSError, ValueError, IndexError):
            continue
    return out


def probe(http: httpx.Client, lease: str, seconds: float) -> tuple[list[float], list[float]]:
    """E-stop and heartbeat round trips (s), one of each every ``PROBE_PERIOD_S``."""
    estops: list[float] = []
    beats: list[float] = []
    t_end = time.monotonic() + seconds
    next_t = time.monotonic()
    while time.monotonic() < t_end:
        t0 = time.perf_counter()
        r = http.post("/api/estop")
        estops.append(time.perf_counter() - t0)
        r.raise_for_status()
        t0 = time.perf_counter()
        r = http.post("/api/control/heartbeat", json={"lease": lease})
        beats.append(time.perf_counter() - t0)
        r.raise_for_status()
        next_t += PROBE_PERIOD_S
        time.sleep(max(0.0, next_t - time.monotonic()))
    return estops, beats


def replay_loop(base: str, run: str, stop: threading.Event, done: list[float]) -> None:
    with httpx.Client(base_url=base, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=300) as http:
        while not stop.is_set():
            t0 = time.monotonic()
            r = http.post(f"/api/runs/{run}/replay")
            if r.status_code != 200:
                print(f"  replay answered {r.status_code}: {r.text[:200]}", flush=True)
                return
            done.append(time.monotonic() - t0)


def raise_probe() -> str:
    try:
        os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(PROBE_RT_PRIORITY))
        return f"probe at SCHED_RR {PROBE_RT_PRIORITY}"
    except (AttributeError, OSError) as exc:
        return f"probe at normal priority (SCHED_RR refused: {getattr(exc, 'strerror', None) or exc})"


def one_server(isolation: str, label: str) -> list[tuple[str, list[float], list[float], list[float]]]:
    rows: list[tuple[str, list[float], list[float], list[float]]] = []
    with tempfile.TemporaryDirectory(prefix="bench-heavy-") as tmp:
        data_dir = Path(tmp)
        seed_calibrated(data_dir)
        server = jobs_server(data_dir, isolation)
        try:
            for line in server.priority_lines():
                print(f"  [{isolation}] {line}", flush=True)
            with httpx.Client(base_url=server.base, headers={"Authorization": f"Bearer {TOKEN}"},
                              timeout=60) as http:
                lease = http.post("/api/control/acquire", json={"client_name": "bench"}).raise_for_status().json()
                data = (SESSION / "data3.csv").read_bytes()
                r = http.post("/api/runs/import", params={"filename": "red-bike.csv"}, content=data,
                              headers={"Content-Type": "text/csv"}, timeout=300)
                r.raise_for_status()
                run = r.json()["run"]
                probe(http, lease["lease"], 1.0)  # warm the connection and the routes
                estops, beats = probe(http, lease["lease"], SECONDS)
                rows.append((f"{label}: idle", estops, beats, []))
                stop = threading.Event()
                done: list[float] = []
                loader = threading.Thread(target=replay_loop, args=(server.base, run, stop, done), daemon=True)
                loader.start()
                time.sleep(0.5)
                estops, beats = probe(http, lease["lease"], SECONDS)
                workers = job_workers(server.proc.pid) or ["none (the jobs run on the server's thread pool)"]
                print(f"  [{isolation}] job workers during the replays: {'; '.join(workers)}", flush=True)
                stop.set()
                loader.join(300)
                rows.append((f"{label}: replay running", estops, beats, done))
        finally:
            server.stop()
    return rows


def main() -> None:
    if not SESSION.is_dir():
        print(f"skipped: the red-bike session is not at {SESSION} (../shared/reference is absent)")
        return
    said = raise_probe()
    print(f"{SECONDS:g} s per condition; a REST e-stop and a REST heartbeat every {PROBE_PERIOD_S * 1000:g} ms; "
          f"{said}", flush=True)
    rows: list[tuple[str, list[float], list[float], list[float]]] = []
    try:
        for rnd in range(1, ROUNDS + 1):
            for isolation in ("thread", "process"):
                rows.extend(one_server(isolation, f"{rnd}. {isolation}"))
    finally:
        with contextlib.suppress(AttributeError, OSError):  # the benches after this one run as before
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    print()
    print("| round. where the replay runs: condition | e-stop p50 | p99 | max | heartbeat p50 | p99 | max "
          "| e-stop p99 / idle | heartbeat p99 / idle | replays done (mean s) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    idle: dict[str, tuple[float, float]] = {}
    for name, estops, beats, done in rows:
        server = name.split(":")[0]
        if name.endswith("idle"):
            idle[server] = (pct(estops, 99), pct(beats, 99))
        e99, b99 = pct(estops, 99), pct(beats, 99)
        ie, ib = idle[server]
        replays = f"{len(done)} ({sum(done) / len(done):.1f})" if done else "-"
        print(f"| {name} | {pct(estops, 50) * 1e3:.2f} ms | {e99 * 1e3:.2f} ms | {max(estops) * 1e3:.1f} ms "
              f"| {pct(beats, 50) * 1e3:.2f} ms | {b99 * 1e3:.2f} ms | {max(beats) * 1e3:.1f} ms "
              f"| {e99 / ie:.2f}x | {b99 / ib:.2f}x | {replays} |")
    load = os.getloadavg()
    print(f"\n(load average {load[0]:.1f} {load[1]:.1f} {load[2]:.1f}; {os.cpu_count()} CPUs)")


if __name__ == "__main__":
    main()
