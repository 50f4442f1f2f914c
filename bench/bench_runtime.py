"""Runtime benchmark: loop timing under load, recorder cost, e-stop latency (figures printed).

Run with ``make bench`` or ``python -m bench bench_runtime``. Every ratio compares figures
measured in the same run, under the same load:

1. Loop timing while a CPU-bound neighbour thread (in this, the host process) and a
   CPU-bound neighbour process run: lateness p50/p99/max and missed deadlines of a bare
   deadline-paced sleep loop (in a thread of the host, and in its own process) against
   the runtime's loop with the simulated devices and the real pipeline (thread
   isolation, process isolation, and process isolation with SCHED_FIFO priority as a
   vehicle computer would run it), at 1 kHz (the segway: the e-scooter's estimator alone costs about
   a millisecond a cycle in Python, see docs/runtime.md), and the e-scooter at its
   configured 100 Hz (the goal: no missed 10 ms deadline). ``BENCH_RUNTIME_S`` sets the
   seconds per case (default 10; the issue asks 30: set it to 30 for the full figure).
   The runtime's loop process runs in a session of its own and asks for a short EEVDF
   time slice where it runs without SCHED_FIFO (``core.runtime.runtime.LOOP_SLICE_S``);
   the same run also measures it in the host's session with that slice and with the
   kernel's default (as before), and the bare loop in a session of its own with the short
   slice (scheduled as the runtime's loop), so the rows show what each does and the
   runtime's ratio is also given against a bare loop scheduled alike (docs/runtime.md,
   "Without SCHED_FIFO").
2. Recorder cost at full rate (every recorded topic at its rate, from the 1 kHz runs):
   CPU share of one core, MB per minute, messages per second; and the rate it sustains
   when fed as fast as possible.
3. E-stop latency: from ``estop()`` to the first actuator command written in the stop,
   p50/p99 over 1000 trials (``BENCH_ESTOP_TRIALS``), at 1 kHz and at 100 Hz: inside one
   process (thread isolation, timed at the write), and across processes (process
   isolation with SCHED_FIFO, an upper bound from the shared loop clock).

``BENCH_RUNTIME_SECTIONS`` picks sections (e.g. ``1`` or ``1,3``; default all): section 2
reads the 1 kHz run of section 1 and runs its own cases too.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import statistics
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from mcap.reader import make_reader

from core.config import ScooterdeckConfig, load_config
from core.messages import SupervisorState
from core.runtime.api import Refused
from core.runtime.bus import TopicBus
from core.runtime.loop import percentile
from core.runtime.recorder import Recorder
from core.runtime.runtime import LOOP_SLICE_S, Runtime, request_loop_slice

REPO = Path(__file__).resolve().parent.parent
DURATION_S = float(os.environ.get("BENCH_RUNTIME_S", "10"))
ESTOP_TRIALS = int(os.environ.get("BENCH_ESTOP_TRIALS", "1000"))
SECTIONS = {x.strip() for x in os.environ.get("BENCH_RUNTIME_SECTIONS", "1,2,3").split(",") if x.strip()}
S = SupervisorState


# --------------------------------------------------------------------------- helpers


def calibrated(name: str, period_s: float | None = None) -> ScooterdeckConfig:
    """A shipped config with a gyro calibration marked present (the simulator needs none)."""
    cfg = load_config(REPO / "configs" / f"{name}.yaml")
    gyro = cfg.calibration.gyro.model_copy(update={"obtained_at": "2025-01-01T00:00:00Z", "method": "manual"})
    update: dict[str, Any] = {"calibration": cfg.calibration.model_copy(update={"gyro": gyro})}
    if period_s is not None:
        update["tasks"] = cfg.tasks.model_copy(update={"imu_period_s": period_s, "control_period_s": period_s})
    return cfg.model_copy(update=update)


def stats_us(lateness: list[float]) -> str:
    s = sorted(lateness)
    return (f"p50 {percentile(s, 50) * 1e6:8.0f} us  p99 {percentile(s, 99) * 1e6:8.0f} us  "
            f"max {(s[-1] if s else 0) * 1e6:8.0f} us")


def bare_loop(period_s: float, duration_s: float) -> tuple[list[float], int]:
    """A deadline-paced sleep loop doing nothing: (lateness of every cycle, missed deadlines)."""
    lateness: list[float] = []
    missed = 0
    t0 = time.monotonic()
    due = t0 + period_s
    end = t0 + duration_s
    while due < end:
        remaining = due - time.monotonic()
        if remaining > 0:
            time.sleep(remaining)
        now = time.monotonic()
        lateness.append(now - due)
        due += period_s
        if due <= now:
            skipped = math.floor((now - due) / period_s) + 1
            missed += skipped
            due += skipped * period_s
    return lateness, missed


def _bare_child(period_s: float, duration_s: float, out: Any, realtime: bool = False,
                slice_s: float | None = None, own_session: bool = False) -> None:
    if own_session:
        os.setsid()
    if realtime:
        from core.runtime.runtime import _set_realtime_priority

        _set_realtime_priority()
    if slice_s is not None:
        request_loop_slice(slice_s)
    out.put(bare_loop(period_s, duration_s))


def bare_process(period_s: float, duration_s: float, realtime: bool = False,
                 slice_s: float | None = None, own_session: bool = False) -> tuple[list[float], int]:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_bare_child, args=(period_s, duration_s, q, realtime, slice_s, own_session))
    p.start()
    result: tuple[list[float], int] = q.get()
    p.join()
    return result


def _burn(stop: Any) -> None:
    x = 0
    while not stop.is_set():
        for i in range(2000):
            x += i * i


class Neighbours:
    """A CPU-bound thread in this process and a CPU-bound process, for as long as it is open."""

    def __enter__(self) -> Neighbours:
        self.stop_thread = threading.Event()
        self.thread = threading.Thread(target=_burn, args=(self.stop_thread,), daemon=True)
        self.thread.start()
        ctx = mp.get_context("spawn")
        self.stop_proc = ctx.Event()
        self.proc = ctx.Process(target=_burn, args=(self.stop_proc,), daemon=True)
        self.proc.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop_thread.set()
        self.stop_proc.set()
        self.thread.join()
        self.proc.join(5)


def recording_extent(paths: list[Path], fallback_s: float) -> tuple[int, float]:
    """(bytes, seconds) of a session's recording: every file of it (one per run, one per
    stretch between runs), from the first message of the first to the last of the last.

    The recorder's ``stats`` count the messages of the whole session, so the rate and the
    CPU share are taken over the whole span, not over the last file (which, after a run,
    is the short idle stretch that follows it: that gave 58785256 msgs/s and 54198.9 % of
    a core).
    """
    size, start, end = 0, None, None
    for path in paths:
        if not path.exists():
            continue
        size += path.stat().st_size
        with path.open("rb") as f:
            stats = make_reader(f).get_summary().statistics  # type: ignore[union-attr]
        if stats is not None and stats.message_count:
            start = stats.message_start_time if start is None else min(start, stats.message_start_time)
            end = stats.message_end_time if end is None else max(end, stats.message_end_time)
    span = (end - start) / 1e9 if start is not None and end is not None and end > start else fallback_s
    return size, span


def start_when_ready(rt: Runtime, speed: float, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            rt.start_run(speed)
            return
        except Refused as exc:
            if time.monotonic() > deadline:
                raise RuntimeError(f"start refused: {exc.reason}") from None
            time.sleep(0.1)


def runtime_case(cfg: ScooterdeckConfig, isolation: str, duration_s: float, speed: float,
                 data_dir: Path, realtime: bool = False, slice_s: float | None = LOOP_SLICE_S,
                 own_session: bool = True) -> dict[str, Any]:
    """Run the runtime with the simulated devices; timing of the cycles after a 1 s warm-up."""
    rt = Runtime(cfg, data_dir=data_dir, isolation=isolation, fsync=True,  # type: ignore[arg-type]
                 realtime_priority=realtime, loop_slice_s=slice_s, own_session=own_session)
    tap = rt.bus.tap(["/loop/cycle"], maxlen=10**7)
    t_wall0 = time.monotonic()
    cpu0 = time.process_time()
    rt.start()
    start_when_ready(rt, speed)
    t_from = rt.now() + 1.0
    time.sleep(duration_s + 1.0)
    t_to = rt.now()
    st = rt.status()
    state = f"{st.state} ({st.reason})" if st.state != S.RUNNING else str(st.state)
    summary = rt.stop()
    wall = time.monotonic() - t_wall0
    cycles = [e.message for e in tap.drain() if t_from <= e.t_s <= t_to]
    rec = rt.recorder
    assert rec is not None and rec.path is not None
    size, span = recording_extent(rec.paths or [rec.path], wall)
    return {
        "lateness": [c.lateness_s for c in cycles],  # type: ignore[attr-defined]
        "compute": [c.compute_s for c in cycles],  # type: ignore[attr-defined]
        "missed": sum(c.missed for c in cycles),  # type: ignore[attr-defined]
        "overruns": sum(1 for c in cycles if c.overrun),  # type: ignore[attr-defined]
        "cycles": len(cycles),
        "state": str(state),
        "recorder_messages": rec.stats.messages,
        "recorder_cpu_s": rec.stats.busy_s,
        "recorder_failed": rec.failed,
        "file_bytes": size,
        "wall_s": wall,
        "span_s": span,
        "host_cpu_s": time.process_time() - cpu0,
        "dropped_frames": summary.dropped_frames if summary is not None else 0,
        "priority": rt.loop_priority,
    }


# --------------------------------------------------------------------------- 1. loop timing


def bench_timing(tmp: Path) -> dict[str, dict[str, Any]]:
    period = 0.001
    d = DURATION_S
    print(f"\n1. loop timing, {d:g} s per case (issue: 30 s; BENCH_RUNTIME_S=30 for that), "
          f"CPU-bound neighbour thread + process running; load average before: {_load()}", flush=True)
    results: dict[str, dict[str, Any]] = {}
    seg = calibrated("segway", period)
    esc = calibrated("escooter")
    with Neighbours():
        lat, missed = bare_loop(period, d)
        results["bare-thread"] = {"lateness": lat, "missed": missed, "cycles": len(lat)}
        lat, missed = bare_process(period, d)
        results["bare-process"] = {"lateness": lat, "missed": missed, "cycles": len(lat)}
        lat, missed = bare_process(period, d, realtime=True)
        results["bare-process-rt"] = {"lateness": lat, "missed": missed, "cycles": len(lat)}
        lat, missed = bare_process(period, d, slice_s=LOOP_SLICE_S, own_session=True)
        results["bare-process-alike"] = {"lateness": lat, "missed": missed, "cycles": len(lat)}
        results["runtime-thread-1k"] = runtime_case(seg, "thread", d, 0.0, tmp / "t1k")
        results["runtime-process-1k"] = runtime_case(seg, "process", d, 0.0, tmp / "p1k")
        results["runtime-process-1k-hostsession"] = runtime_case(seg, "process", d, 0.0, tmp / "p1kh",
                                                                 own_session=False)
        results["runtime-process-1k-before"] = runtime_case(seg, "process", d, 0.0, tmp / "p1kb", slice_s=None,
                                                            own_session=False)
        results["runtime-process-rt-1k"] = runtime_case(seg, "process", d, 0.0, tmp / "r1k", realtime=True)
        results["runtime-thread-100"] = runtime_case(esc, "thread", d, 2.5, tmp / "t100")
        results["runtime-process-100"] = runtime_case(esc, "process", d, 2.5, tmp / "p100")
        results["runtime-process-rt-100"] = runtime_case(esc, "process", d, 2.5, tmp / "r100", realtime=True)
    rows = [
        ("bare sleep loop, thread of the host", "bare-thread", None),
        ("bare sleep loop, own process", "bare-process", None),
        ("bare sleep loop, own process, SCHED_FIFO", "bare-process-rt", None),
        (f"bare sleep loop, own process+session, {LOOP_SLICE_S * 1e3:g} ms slice", "bare-process-alike",
         "bare-process"),
        ("runtime, segway 1 kHz, thread isolation", "runtime-thread-1k", "bare-thread"),
        ("runtime, segway 1 kHz, process isolation", "runtime-process-1k", "bare-process"),
        ("runtime, segway 1 kHz, process, host's session", "runtime-process-1k-hostsession", "bare-process"),
        ("  ... host's session, default slice (before)", "runtime-process-1k-before", "bare-process"),
        ("runtime, segway 1 kHz, process, SCHED_FIFO", "runtime-process-rt-1k", "bare-process-rt"),
        ("runtime, e-scooter 100 Hz, thread isolation", "runtime-thread-100", None),
        ("runtime, e-scooter 100 Hz, process isolation", "runtime-process-100", None),
        ("runtime, e-scooter 100 Hz, process, SCHED_FIFO", "runtime-process-rt-100", None),
    ]
    for label, key, base in rows:
        r = results[key]
        line = f"  {label:48s} {stats_us(r['lateness'])}  missed {r['missed']:5d} of {r['cycles'] + r['missed']}"
        if base is not None:
            b99 = percentile(sorted(results[base]["lateness"]), 99)
            r99 = percentile(sorted(r["lateness"]), 99)
            line += f"  p99 ratio {r99 / b99:5.2f}x (goal <= 1.5x)" if b99 > 0 else ""
            a99 = percentile(sorted(results["bare-process-alike"]["lateness"]), 99)
            if key == "runtime-process-1k" and a99 > 0:  # against a bare loop scheduled as the runtime's
                line += f"; {r99 / a99:5.2f}x the bare loop in its own session with the slice"
        print(line, flush=True)
        if "compute" in r:
            comp = sorted(r["compute"])
            print(f"  {'':48s} compute p50 {percentile(comp, 50) * 1e6:6.0f} us  "
                  f"p99 {percentile(comp, 99) * 1e6:6.0f} us  overruns {r['overruns']}  final state {r['state']}",
                  flush=True)
            print(f"  {'':48s} loop priority: {r['priority']}", flush=True)
    for key in ("runtime-thread-100", "runtime-process-100", "runtime-process-rt-100"):
        r = results[key]
        late10 = sum(1 for lat, comp in zip(r["lateness"], r["compute"], strict=True) if lat + comp > 0.010)
        print(f"  {key}: cycles ending after their 10 ms deadline: {late10}; missed deadlines: {r['missed']}"
              " (goal: 0)", flush=True)
    print(f"  load average after: {_load()}", flush=True)
    return results


def _load() -> str:
    return " ".join(f"{x:.1f}" for x in os.getloadavg())


# --------------------------------------------------------------------------- 2. recorder


def bench_recorder(results: dict[str, dict[str, Any]], tmp: Path) -> None:
    print("\n2. recorder at full rate (every recorded topic at its rate; the runs of section 1 had neighbours,"
          " these have none)", flush=True)
    d = DURATION_S
    quiet = {
        "1 kHz segway, process + FIFO": runtime_case(calibrated("segway", 0.001), "process", d, 0.0, tmp / "q1k",
                                                     realtime=True),
        "100 Hz e-scooter, process + FIFO": runtime_case(calibrated("escooter"), "process", d, 2.5, tmp / "q100",
                                                         realtime=True),
        "1 kHz segway (loaded, section 1)": results["runtime-process-rt-1k"],
    }
    for key, r in quiet.items():
        wall = r["span_s"]
        mb_min = r["file_bytes"] / 1e6 / wall * 60
        print(f"  {key:34s} {r['recorder_messages'] / wall:8.0f} msgs/s  {mb_min:6.2f} MB/min"
              f"  recorder thread CPU {100 * r['recorder_cpu_s'] / wall:5.1f} % of one core"
              f"  host process CPU {100 * r['host_cpu_s'] / r['wall_s']:5.1f} %"
              f"  frames the host could not take: {r['dropped_frames']}"
              + (f"  FAILED: {r['recorder_failed']}" if r["recorder_failed"] else ""), flush=True)
    # sustained: feed a tap as fast as possible and time the drain
    cfg = calibrated("escooter")
    bus = TopicBus()
    tap = bus.tap(maxlen=10**7)
    from core.messages import ControllerInternals, ImuSample, LeanSteerEstimate
    from core.runtime.topics import encode

    samples = [
        ("/imu", ImuSample(t_s=0.0, gyro_rad_s=(0.01, -0.02, 0.003), accel_m_s2=(0.1, -0.2, 9.81))),
        ("/estimate", LeanSteerEstimate(t_s=0.0, x_m=1.0, y_m=2.0, yaw_rad=0.3, roll_rad=0.01, roll_rate_rad_s=0.0,
                                        steer_rad=0.02, speed_m_s=2.5, covariance_diag=(0.001,) * 7)),
        ("/controller", ControllerInternals(t_s=0.0, controller="pd", roll_ref_rad=0.01, steer_rate_cmd_rad_s=0.1)),
    ]
    n = 150_000
    encoded = [(t, type(m).__name__, encode(m)) for t, m in samples]
    for i in range(n):
        topic, model, data = encoded[i % 3]
        bus.publish_json(topic, model, data, i * 1e-4)
    rec = Recorder(tmp / "sustain", cfg, config_version=None, epoch_ns=time.time_ns(), fsync=False)
    t0 = time.perf_counter()
    rec.start(tap)
    while rec.stats.messages < n and rec.failed is None:
        time.sleep(0.01)
    dt = time.perf_counter() - t0
    rec.stop()
    print(f"  sustained, pre-encoded JSON (the process-isolation path): {n / dt:8.0f} msgs/s", flush=True)
    bus2 = TopicBus()
    tap2 = bus2.tap(maxlen=10**7)
    for i in range(n // 3):
        topic, msg = samples[i % 3]
        bus2.publish(topic, msg, t_s=i * 1e-4)
    rec2 = Recorder(tmp / "sustain2", cfg, config_version=None, epoch_ns=time.time_ns(), fsync=False)
    t0 = time.perf_counter()
    rec2.start(tap2)
    while rec2.stats.messages < n // 3 and rec2.failed is None:
        time.sleep(0.01)
    dt = time.perf_counter() - t0
    rec2.stop()
    print(f"  sustained, models encoded by the recorder (thread isolation): {n // 3 / dt:8.0f} msgs/s", flush=True)


# --------------------------------------------------------------------------- 3. e-stop latency


def estop_latency(cfg: ScooterdeckConfig, trials: int, tmp: Path, isolation: str = "thread",
                  realtime: bool = False) -> tuple[list[float], list[str]]:
    """Seconds from estop() to the first actuator command of the stop, per trial; and the repeated trials.

    Thread isolation: both ends are in this process, the actuator write is timed by a hook
    on the loop. Process isolation: the write happens in the loop's process, so the figure
    is an upper bound from the loop clock (shared by both processes): the start of the cycle
    that latched the e-stop plus that cycle's whole compute time, minus the time of the call.
    A vehicle that fell (a monitor stopped it under load) gets a fresh simulator.
    """
    out: list[float] = []
    skipped: list[str] = []
    attempts = 0
    while len(out) < trials and attempts < 20:
        attempts += 1
        rt = Runtime(cfg, data_dir=tmp / f"attempt{attempts}", isolation=isolation,  # type: ignore[arg-type]
                     record=False, realtime_priority=realtime)
        try:
            _estop_trials(rt, cfg, trials - len(out), out, skipped)
        except RuntimeError as exc:
            skipped.append(f"new simulator after: {exc}"[:120])
        finally:
            rt.stop()
    return out, skipped


def _estop_trials(rt: Runtime, cfg: ScooterdeckConfig, trials: int, out: list[float], skipped: list[str]) -> None:
    tap = rt.bus.tap(["/supervisor/events", "/loop/cycle"], maxlen=10**6)
    rt.start()
    hits: list[float] = []
    want: dict[str, float | None] = {"t_req": None}
    loop = rt.loop
    if loop is not None:
        def on_write(role: str, cmd: Any) -> None:
            t_req = want["t_req"]
            if t_req is not None and loop.supervisor.mode in ("estop", "hold"):
                hits.append(time.perf_counter() - t_req)
                want["t_req"] = None

        loop.on_actuator_write = on_write

    def settle_and_restart() -> None:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            if rt.status().state in (S.ESTOP, S.FAULT):
                try:
                    rt.reset_estop("bench")
                except Refused:
                    time.sleep(0.001)
                    continue
            if rt.status().state == S.READY:
                break
            time.sleep(0.001)
        start_when_ready(rt, 0.0, timeout_s=5.0)

    def from_loop_clock(t_call: float, timeout_s: float = 2.0) -> float | None:
        deadline = time.monotonic() + timeout_s
        seen: list[Any] = []
        while time.monotonic() < deadline:
            seen += tap.drain()
            # (an e-stop called between a cycle's wake-up and its latch check latches in that very cycle)
            ev = next((e for e in seen if e.topic == "/supervisor/events" and e.message.state == S.ESTOP), None)
            if ev is not None:
                cyc = next((e for e in seen if e.topic == "/loop/cycle" and e.t_s == ev.t_s), None)
                if cyc is not None:
                    return max(0.0, float(ev.t_s + cyc.message.compute_s - t_call))
            time.sleep(0.0005)
        return None

    start_when_ready(rt, 0.0)
    period = cfg.tasks.control_period_s
    for i in range(trials):
        if rt.status().state != S.RUNNING:
            skipped.append(rt.status().reason)  # a monitor stopped the run (e.g. overruns under load)
            settle_and_restart()
        time.sleep(period * ((i * 0.618) % 1.0))  # spread over the phase of the cycle
        n = len(hits)
        tap.drain()
        t_call = rt.now()
        want["t_req"] = time.perf_counter()
        rt.estop("bench", "estop:bench")
        got: float | None = None
        if loop is not None:
            deadline = time.monotonic() + 2.0
            while len(hits) == n and time.monotonic() < deadline:
                time.sleep(0.0002)
            got = hits[-1] if len(hits) > n else None
        else:
            got = from_loop_clock(t_call)
        want["t_req"] = None
        if got is None:
            skipped.append("no stop command within 2 s")
        else:
            out.append(got)
        settle_and_restart()


def bench_estop(tmp: Path) -> None:
    print(f"\n3. e-stop latency, estop() -> first actuator command of the stop, {ESTOP_TRIALS} trials each",
          flush=True)
    # the e-scooter: the simulator holds it upright at standstill, so every trial can restart at once
    # (a segway whose motors the stop has cut falls over, as it should)
    cases = (
        ("thread isolation, e-scooter 1 kHz", calibrated("escooter", 0.001), "thread", False),
        ("thread isolation, e-scooter 100 Hz", calibrated("escooter"), "thread", False),
        ("process + SCHED_FIFO, e-scooter 1 kHz (bound)", calibrated("escooter", 0.001), "process", True),
        ("process + SCHED_FIFO, e-scooter 100 Hz (bound)", calibrated("escooter"), "process", True),
    )
    for i, (label, cfg, isolation, rt_prio) in enumerate(cases):
        lat, skipped = estop_latency(cfg, ESTOP_TRIALS, tmp / f"estop{i}", isolation, rt_prio)
        lat.sort()
        period = cfg.tasks.control_period_s
        print(f"  {label:48s} p50 {percentile(lat, 50) * 1e3:7.3f} ms  p99 {percentile(lat, 99) * 1e3:7.3f} ms  "
              f"max {lat[-1] * 1e3:7.3f} ms  (period {period * 1e3:g} ms; mean "
              f"{statistics.fmean(lat) * 1e3:.3f} ms)", flush=True)
        if skipped:
            print(f"  {'':48s} ({len(skipped)} trials repeated: {sorted(set(skipped))[:2]})", flush=True)


def main() -> None:
    with tempfile.TemporaryDirectory(prefix="bench-runtime-") as d:
        tmp = Path(d)
        results = bench_timing(tmp) if "1" in SECTIONS or "2" in SECTIONS else {}
        if "2" in SECTIONS:
            bench_recorder(results, tmp)
        if "3" in SECTIONS:
            bench_estop(tmp)


if __name__ == "__main__":
    main()
