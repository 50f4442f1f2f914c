"""Where an e-stop's time goes: each trial split into client, loopback, server read, latch and loop cycle.

A diagnostic beside ``bench_server`` (not part of ``python -m bench``: its name does not
start with ``bench_``). It starts ``scooterdeck serve`` through a launcher that stamps, on
the one ``CLOCK_MONOTONIC`` of the host, the server's read of each ``POST /api/estop``
(uvicorn's ``H11Protocol.data_received``), the handler's latch
(``SharedEstopLatch.request``) and every garbage collection over 1 ms (``gc.callbacks``),
into a file. It then runs e-stop trials idle and under ``bench_server``'s load with
``bench_server``'s probe and sender, and, as root with ``tcpdump``, captures the e-stop
requests' packets on loopback. Per kind and condition it prints p50 / p99 of the whole and
the worst trials split into: send -> wire (the client), wire -> read (the server's event
loop), read -> latch (the handler), latch -> cycle (the loop process).

    PYTHONPATH=$PWD python -m bench.estop_split [idle trials per kind, default 60] [load seconds, default 40]

``ESTOP_SPLIT_NOFREEZE=1`` keeps the server from freezing its start-up objects
(``gc.freeze`` in ``server.app.serve``), to compare the collections' pauses.
docs/runtime.md ("The e-stop path") has what it found.
"""

from __future__ import annotations

import bisect
import gc
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from bench import bench_server as B  # noqa: N812 (short: used on every line)

LAUNCH = "--serve"


# --------------------------------------------------------------------------- the launcher (in the server)


def _launch(argv: list[str]) -> int:
    log_fd = os.open(os.environ["ESTOP_SPLIT_LOG"], os.O_WRONLY | os.O_CREAT | os.O_APPEND)

    def stamp(tag: str, extra: str = "") -> None:
        thread = threading.current_thread().name.replace(" ", "_")
        os.write(log_fd, f"{tag} {time.monotonic():.6f} {thread} {extra}\n".encode())

    from uvicorn.protocols.http import h11_impl

    from core.runtime import link

    read = h11_impl.H11Protocol.data_received
    request = link.SharedEstopLatch.request

    def data_received(self: h11_impl.H11Protocol, data: bytes) -> None:
        if data[:20].startswith(b"POST /api/estop"):
            stamp("read")
        read(self, data)

    def latch(self: link.SharedEstopLatch, reason: str, source: str) -> None:
        if reason == "remote e-stop" or source.startswith("estop:ws"):  # the first of each e-stop
            stamp("latch", source)
        request(self, reason, source)

    h11_impl.H11Protocol.data_received = data_received  # type: ignore[method-assign]
    link.SharedEstopLatch.request = latch  # type: ignore[method-assign]
    began = [0.0]

    def collected(phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            began[0] = time.monotonic()
        elif (took := time.monotonic() - began[0]) > 0.001:
            stamp("gc", f"gen{info['generation']} {took * 1000:.2f}")

    gc.callbacks.append(collected)
    if os.environ.get("ESTOP_SPLIT_NOFREEZE"):
        gc.freeze = lambda: None
    from scooterdeck.cli import main

    return main(argv)


# --------------------------------------------------------------------------- the trials


class SplitServer(B.ServerProcess):
    """``bench_server``'s server, started through the launcher above."""

    def __init__(self, data_dir: Path, log: Path) -> None:
        super().__init__(data_dir, env={"ESTOP_SPLIT_LOG": str(log)}, launcher=["-m", "bench.estop_split", LAUNCH])


Trial = tuple[float, float]  # (client send, the latching cycle), this host's monotonic clock


def trials(probe: B.Probe, send: Callable[[], float], n: int, budget_s: float) -> list[Trial]:
    out: list[Trial] = []
    t_end = time.monotonic() + budget_s
    probe.to_ready()
    while len(out) < n and time.monotonic() < t_end:
        time.sleep(0.002 + 0.011 * (len(out) % 11) / 11)  # spread the sends over the control period
        t = send()
        out.append((t, probe.wait_event("ESTOP", t)["t_s"] + probe.offset))
        probe.reset_after_estop()
    return out


def capture(ports: tuple[int, int], pcap: Path) -> subprocess.Popen[bytes] | None:
    """Loopback capture of the POSTs to ``ports`` (None without tcpdump or root)."""
    if shutil.which("tcpdump") is None or os.geteuid() != 0:
        return None
    post = "tcp[((tcp[12:1] & 0xf0) >> 2):4] = 0x504f5354"  # the payload starts with "POST"
    proc = subprocess.Popen(
        ["tcpdump", "-i", "lo", "-U", "-w", str(pcap), "--time-stamp-precision=micro",
         f"tcp dst port ({ports[0]} or {ports[1]}) and ({post})"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    time.sleep(1.0)  # tcpdump takes a moment to listen
    return proc


def packet_times(pcap: Path, realtime_minus_mono: float) -> list[float]:
    if not pcap.exists():
        return []
    out = subprocess.run(["tcpdump", "-r", str(pcap), "-tt", "--time-stamp-precision=micro"],
                         capture_output=True, text=True, check=False).stdout
    return sorted(float(line.split()[0]) - realtime_minus_mono for line in out.splitlines() if line.strip())


def first_after(times: list[float], t: float) -> float:
    i = bisect.bisect_left(times, t - 0.0005)
    return times[i] if i < len(times) else float("nan")


def report(results: dict[str, list[Trial]], log: Path, wire: list[float]) -> None:
    stamps = [line.split() for line in log.read_text().splitlines()]
    reads = sorted(float(s[1]) for s in stamps if s[0] == "read")
    latches = sorted(float(s[1]) for s in stamps if s[0] == "latch")
    first = min((t for tr in results.values() for t, _ in tr), default=0.0)
    print("e-stop trials split (ms): client send -> wire -> server read -> latch -> the latching cycle")
    for name, tr in results.items():
        rows = []
        for t, cycle in tr:
            rest = "websocket" not in name  # the websocket's frames are masked: no read or wire stamp
            la = first_after(latches, t)
            rows.append((cycle - t, first_after(wire, t) - t if rest and wire else float("nan"),
                         first_after(reads, t) - t if rest else float("nan"), la - t, cycle - la))
        total = [r[0] for r in rows]
        print(f"  {name:18} {len(rows):4} trials: p50 {B.pct(total, 50) * 1e3:6.2f}, p99 {B.pct(total, 99) * 1e3:6.2f}"
              f", max {max(total) * 1e3:6.2f}")
        parts = (("send -> latch", 5), ("send -> wire", 1), ("wire -> read", 2), ("read -> latch", 3),
                 ("latch -> cycle", 4))
        for label, i in parts:
            if i == 5:
                part = [r[3] for r in rows]
            elif i == 2:
                part = [r[2] - r[1] for r in rows]
            elif i == 3:
                part = [r[3] - r[2] for r in rows]
            else:
                part = [r[i] for r in rows]
            part = [p for p in part if p == p]
            if part:
                print(f"      {label:15} p50 {B.pct(part, 50) * 1e3:6.2f}  p99 {B.pct(part, 99) * 1e3:6.2f}  "
                      f"max {max(part) * 1e3:6.2f}")
        for r in sorted(rows, reverse=True)[:3]:
            t, w, rd, la, lc = (x * 1e3 for x in (r[0], r[1], r[2] - r[1], r[3] - r[2], r[4]))
            print(f"      worst: total {t:6.2f} = send->wire {w:6.2f}, ->read {rd:6.2f}, ->latch {la:6.2f}, "
                  f"latch->cycle {lc:6.2f}")
    pauses = [(float(s[1]), s[3], float(s[4])) for s in stamps if s[0] == "gc" and float(s[1]) >= first]
    shown = ", ".join(f"{g} {d:.1f}" for _, g, d in sorted(pauses, key=lambda p: -p[2])[:8])
    print(f"garbage collections over 1 ms during the trials: {len(pauses)}; longest (ms): {shown or '-'}")


def main(idle_trials: int = 60, load_seconds: float = 40.0) -> None:
    with tempfile.TemporaryDirectory(prefix="estop-split-") as tmp:
        log, pcap = Path(tmp) / "stamps.log", Path(tmp) / "estop.pcap"
        data = Path(tmp) / "data"
        B.seed_calibrated(data)
        server = SplitServer(data, log)
        probe = B.Probe(server.base, server.estop_base)
        dump = capture((server.port, server.estop_port), pcap)
        realtime_minus_mono = min(time.time() - time.monotonic() for _ in range(1000))
        kinds = [("REST", probe.estop_rest), ("websocket", probe.estop_ws), ("listener", probe.estop_listener)]
        results: dict[str, list[Trial]] = {}
        try:
            for kind, send in kinds:
                results[f"idle {kind}"] = trials(probe, send, idle_trials, 60)
            load = subprocess.Popen(
                [sys.executable, "-m", "bench.bench_server", "--load", server.base, str(load_seconds),
                 repr(probe.offset)], cwd=B.REPO, stdout=subprocess.DEVNULL,
            )
            time.sleep(3.0)
            for kind, send in kinds:
                results[f"load {kind}"] = trials(probe, send, 1000, (load_seconds - 6) / len(kinds))
            load.wait(load_seconds + 60)
        finally:
            probe.close()
            server.stop()
            if dump is not None:
                dump.terminate()
                dump.wait(10)
        print(f"e-stop sender: {probe.sender.priority}; load average {os.getloadavg()[0]:.1f} on "
              f"{os.cpu_count()} CPUs; packet capture {'on' if dump is not None else 'off (needs root and tcpdump)'}")
        report(results, log, packet_times(pcap, realtime_minus_mono))


if __name__ == "__main__":
    if sys.argv[1:2] == [LAUNCH]:
        sys.exit(_launch(sys.argv[2:]))
    main(*(f(a) for f, a in zip((int, float), sys.argv[1:3], strict=False)))
