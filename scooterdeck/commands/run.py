"""``scooterdeck run``: the real loop, headless, in real time, against the configured drivers.

    scooterdeck run --config FILE --duration S [--out DIR] [--json]
                    [--calibrate S] [--speed V] [--isolation process|thread] [--realtime]

The runtime starts exactly as the server starts it (drivers from ``core.drivers.factory``,
simulated where the config says ``kind: sim``; the loop in its own process; an MCAP
recording in ``--out``), runs for ``--duration`` seconds and stops. By default nothing
moves: the loop reads the sensors, runs the estimator and records. ``--calibrate S`` first
runs the gyro calibration for S seconds and uses its result for this run (as the server
does once an operator accepts it; nothing is saved). ``--speed V`` also starts a run at
V m/s once the start checks pass (they must: a refusal is printed with its reasons and
the exit code is 1) and ends it with a controlled stop a second before the end (a
simulated lean-steer vehicle is caught at the stop's catch speed, docs/runtime.md).
Ctrl-C ends early, the same way. Prints the loop statistics, the supervisor's events and
the path of the recording (``--json``: one JSON document).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import sys
import threading
import time
from pathlib import Path
from types import FrameType
from typing import Any

from core.config import ConfigError, load_config
from core.messages import SupervisorState
from core.runtime.api import Refused


def register(sub: Any) -> None:
    run = sub.add_parser("run", help="run the control loop headless in real time and record it")
    run.add_argument("--config", required=True, metavar="FILE", help="vehicle config (YAML)")
    run.add_argument("--duration", required=True, type=float, metavar="S", help="seconds to run")
    run.add_argument("--out", default="runs", metavar="DIR", help="directory of the recordings (default: runs)")
    run.add_argument("--json", action="store_true", help="machine-readable output")
    run.add_argument("--calibrate", type=float, default=None, metavar="S",
                     help="first calibrate the gyro for S seconds (the vehicle must stand still)")
    run.add_argument("--speed", type=float, default=None, metavar="V",
                     help="also start a run at V m/s (it must pass the start checks)")
    run.add_argument("--isolation", choices=("process", "thread"), default="process",
                     help="where the loop runs (default: its own process)")
    run.add_argument("--realtime", action="store_true",
                     help="ask for SCHED_FIFO (or nice -10) for the loop's process")
    run.set_defaults(handler=_run)


def _ms(seconds: float) -> str:
    return f"{seconds * 1e3:.3f} ms"


def _run(args: argparse.Namespace) -> int:
    from core.runtime.runtime import Runtime

    if not (args.duration > 0):
        print("error: --duration must be positive", file=sys.stderr)
        return 2
    try:
        config = load_config(args.config)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = signal.signal(signal.SIGINT, on_signal)
    refused: str | None = None
    rt = Runtime(config, data_dir=Path(args.out), isolation=args.isolation, realtime_priority=args.realtime)
    try:
        rt.start()
        t_end = time.monotonic() + args.duration
        if args.calibrate is not None:
            refused = _calibrate(rt, args.calibrate, stop)
        if args.speed is not None and refused is None:
            refused = _start(rt, args.speed, t_end, stop)
        running = args.speed is not None and refused is None
        while not stop.is_set() and time.monotonic() < t_end - (1.0 if running else 0.0):
            stop.wait(0.05)
        if args.speed is not None and rt.status().state == SupervisorState.RUNNING:
            try:
                rt.stop_run("end of the headless run")
                _catch_if_simulated(rt, config)
                rt.wait_for_state([SupervisorState.READY, SupervisorState.ESTOP, SupervisorState.FAULT], 30.0)
            except (Refused, TimeoutError):
                pass
    finally:
        summary = rt.stop()
        signal.signal(signal.SIGINT, previous)
    events = [e.model_dump(mode="json") for e in rt.events(1000)]
    # The run's own file when there was a run (the recorder starts one per run), else the session's.
    run_files = rt.run_recording_paths
    recording_path = run_files[-1] if run_files else rt.recording_path
    recording = str(recording_path) if recording_path is not None else None
    failed = rt.recorder.failed if rt.recorder is not None else None
    result: dict[str, Any] = {
        "config": str(args.config),
        "vehicle": config.name,
        "isolation": args.isolation,
        "duration_s": args.duration,
        "recording": recording,
        "recordings": [str(p) for p in rt.recording_paths],
        "recording_error": failed,
        "loop": summary.as_dict() if summary is not None else None,
        "start_refused": refused,
        "events": events,
    }
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        _print_human(result)
    return 1 if refused else 0


def _catch_if_simulated(rt: Any, config: Any, timeout_s: float = 30.0) -> None:
    """A lean-steer stop waits at the catch speed for the operator's catch: in simulation the
    run confirms it (the simulator's person holds the scooter upright); on hardware nobody is
    there to catch it, so nothing is confirmed and the shutdown's e-stop ends the run."""
    drivers = config.drivers
    roles = (drivers.imu, drivers.gnss, drivers.steering, drivers.drive, drivers.wheels)
    if any(d is not None and d.kind != "sim" for d in roles):
        return
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        status = rt.bus.latest_message("/supervisor/state")
        if status is None or status.state != SupervisorState.STOPPING:
            return
        if getattr(status, "awaiting_catch", False):
            with contextlib.suppress(Refused):
                rt.catch_vehicle("run: simulated catch")
            return
        time.sleep(0.02)


def _calibrate(rt: Any, duration_s: float, stop: threading.Event) -> str | None:
    """Run the gyro calibration and take its result into the config in use; the refusal if any."""
    try:
        rt.start_gyro_calibration(duration_s)
    except Refused as exc:
        return f"calibration refused: {exc.reason}"
    while not stop.is_set():
        progress = rt.gyro_calibration()
        if progress.state == "rejected":
            return f"calibration rejected: {progress.reason}"
        if progress.state == "done" and progress.result is not None:
            result = progress.result
            cfg = rt.config
            gyro = cfg.calibration.gyro.model_copy(update={
                "bias_x_rad_s": result.bias_rad_s[0], "bias_y_rad_s": result.bias_rad_s[1],
                "bias_z_rad_s": result.bias_rad_s[2], "noise_x_rad_s": result.noise_rad_s[0],
                "noise_y_rad_s": result.noise_rad_s[1], "noise_z_rad_s": result.noise_rad_s[2],
                "obtained_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "method": "gyro-calibration",
            })
            new = cfg.model_copy(update={"calibration": cfg.calibration.model_copy(update={"gyro": gyro})})
            try:
                rt.apply_config(new, rt.config_version)
            except Refused as exc:
                return f"calibration not applied: {exc.reason}"
            return None
        stop.wait(0.05)
    return "interrupted"


def _start(rt: Any, speed: float, t_end: float, stop: threading.Event) -> str | None:
    """Start a run once the start checks pass (sensors need a moment after start-up)."""
    last = "no attempt"
    while not stop.is_set() and time.monotonic() < t_end - 1.0:
        try:
            rt.start_run(speed)
            return None
        except Refused as exc:
            last = exc.reason
            if "stale" not in last and "no state estimate" not in last:
                return last
        stop.wait(0.1)
    return last


def _print_human(r: dict[str, Any]) -> None:
    print(f"vehicle: {r['vehicle']} ({r['isolation']} isolation, {r['duration_s']:g} s)")
    loop = r["loop"]
    if loop is not None:
        print(f"loop: {loop['cycles']} cycles at period {_ms(loop['period_s'])} over {loop['duration_s']:.2f} s")
        print(f"  lateness p50 {_ms(loop['lateness_p50_s'])}  p99 {_ms(loop['lateness_p99_s'])}  "
              f"max {_ms(loop['lateness_max_s'])}")
        print(f"  compute  p50 {_ms(loop['compute_p50_s'])}  p99 {_ms(loop['compute_p99_s'])}  "
              f"max {_ms(loop['compute_max_s'])}")
        print(f"  overruns {loop['overruns']}, missed deadlines {loop['missed_deadlines']}")
        print(f"  final state {loop['final_state']}: {loop['final_reason']}")
    if r["start_refused"]:
        print(f"start refused: {r['start_refused']}")
    for e in r["events"]:
        cat = f" (category {e['stop_category']})" if e["stop_category"] is not None else ""
        print(f"  {e['t_s']:9.3f} s  {e['previous']} -> {e['state']}: {e['reason']} [{e['source']}]{cat}")
    print(f"recording: {r['recording'] or 'none'}" + (f" ({r['recording_error']})" if r["recording_error"] else ""))
