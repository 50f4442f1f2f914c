"""``scooterdeck sim`` and ``scooterdeck sweep speed|gains``: closed-loop runs and the thesis' sweeps.

``sim`` runs one closed loop (``core.closedloop.run_closed_loop``: the simulated drivers
and the configured pipeline on the runtime's own control cycle, supervisor included, on a
virtual clock) and prints its metrics and the supervisor's stop, if any; ``sweep speed`` and
``sweep gains`` run many scenarios (``core.sweep.sweep``) as S1 section 4.1 and appendix C
did: by default each one a full closed loop like ``sim``, spread over this machine's cores
or a Dask cluster (``--scheduler``); with ``--ideal`` all at once on the true-state batch.
A progress bar goes to stderr when stderr is a terminal and ``--json`` is not given.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from core.config import LEAN_STEER_CONTROLLERS, LEAN_STEER_KINDS, SEGWAY_CONTROLLERS, ConfigError, load_config
from core.sweep import INITIAL_ANGLE_DEG


def register(sub: Any) -> None:
    sim = sub.add_parser("sim", help="run one closed loop in simulation and print its metrics")
    sim.add_argument("--config", required=True, metavar="FILE")
    sim.add_argument(
        "--controller", choices=(*LEAN_STEER_CONTROLLERS, *SEGWAY_CONTROLLERS), help="default: control.active"
    )
    sim.add_argument("--speed", type=float, metavar="V", help="m/s (default: trajectory.reference_speed_m_s; segway 0)")
    traj = sim.add_mutually_exclusive_group()
    traj.add_argument("--trajectory", choices=("line", "circle", "ascending_sine"), help="default: the configured one")
    traj.add_argument(  # (logs) LabVIEW's trajectorymat CSV
        "--trajectory-file", type=Path, metavar="FILE.csv",
        help="a trajectorymat CSV (X m, Y m, Psi rad, Vref m/s per row); its Vref unless --speed",
    )
    start = sim.add_mutually_exclusive_group()
    start.add_argument("--initial-roll-deg", type=float, metavar="A", help="lean-steer: initial roll (deg)")
    start.add_argument("--initial-pitch-deg", type=float, metavar="A", help="segway: initial pitch (deg)")
    sim.add_argument("--duration", type=float, default=20.0, metavar="S", help="simulated seconds (default 20)")
    sim.add_argument("--seed", type=int, metavar="N", help="default: simulation.seed")
    sim.add_argument(
        "--no-follow",
        dest="follow",
        action="store_false",
        help="lean-steer: balance straight on (roll reference 0) instead of following the trajectory",
    )
    sim.add_argument("--out", type=Path, metavar="RUN.mcap", help="record the run to MCAP")
    sim.add_argument("--json", action="store_true", help="machine-readable output")
    sim.set_defaults(handler=_sim)

    sweep = sub.add_parser(
        "sweep",
        help="sweeps over speed or controller gains (S1 4.1, app. C)",
        description=SWEEP_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ssub = sweep.add_subparsers(dest="sweep_command", required=True, metavar="SUBCOMMAND")
    speed = ssub.add_parser(
        "speed",
        help="which speeds balance; the minimum stable speed",
        description=SWEEP_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    speed.add_argument("--config", required=True, metavar="FILE")
    speed.add_argument("--from", dest="start", type=float, required=True, metavar="A", help="m/s")
    speed.add_argument("--to", dest="stop", type=float, required=True, metavar="B", help="m/s (included on a step)")
    speed.add_argument("--step", type=float, required=True, metavar="S", help="m/s")
    _sweep_options(speed)
    speed.set_defaults(handler=_sweep_speed)
    gains = ssub.add_parser(
        "gains",
        help="a grid of balancing gains at one speed (pd: kp, kd; cascade/path: outer P, inner P)",
        description=SWEEP_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    gains.add_argument("--config", required=True, metavar="FILE")
    gains.add_argument("--kp", required=True, metavar="LIST", help="comma-separated, e.g. 1,1.3,2")
    gains.add_argument("--kd", required=True, metavar="LIST", help="comma-separated")
    gains.add_argument("--speed", type=float, required=True, metavar="V", help="m/s")
    _sweep_options(gains)
    gains.set_defaults(handler=_sweep_gains)


SWEEP_DESCRIPTION = """\
Each scenario runs twice with the same seed: pushed (starting at a roll, segway: pitch,
of --push-deg) and, its twin, without the push.

By default every run is the full closed loop, exactly `scooterdeck sim --speed V
--initial-roll-deg PUSH --seed S`: simulated devices, the estimator in the loop, the
configured controller following the configured trajectory, the supervisor's limits. Runs
go to a local process pool (one per core; --workers) or, with --scheduler, to a Dask
cluster. --ideal runs every scenario at once on the vectorized true-state model instead
(no sensors, estimator or actuator lag; constant speed), with the same control laws.
--no-follow asks the thesis' question (S1 eq. (12)): the balancing loop alone, roll
reference 0, straight on; following the trajectory, the path tracker's own roll feedback
moves the boundary (docs/control.md, "Sweeps").

  fell    the pushed run reached safety.max_roll_deg (segway: max_pitch_deg), the limit
          where the supervisor stops a run, or the simulated vehicle fell.
  stable  neither run fell, and the push died out: the largest |angle difference| between
          the pushed run and its twin over the last quarter of the run is below half of
          the largest over the first quarter, or below 0.25 deg.

The minimum stable speed is the lowest speed from which every faster swept speed is
stable. A scenario faster than safety.max_speed_m_s runs with that limit raised to its
speed (the supervisor would refuse the start); the drive's own limits stay.
"""


def _sweep_options(parser: Any) -> None:
    parser.add_argument("--duration", type=float, default=20.0, metavar="S", help="simulated seconds (default 20)")
    parser.add_argument(
        "--push-deg", type=float, default=INITIAL_ANGLE_DEG, metavar="A", help="initial roll/pitch push (default 2)"
    )
    parser.add_argument("--seed", type=int, metavar="N", help="sensor seed of every run (default: simulation.seed)")
    parser.add_argument("--ideal", action="store_true", help="true-state batch instead of the full cycle")
    parser.add_argument(
        "--no-follow",
        dest="follow",
        action="store_false",
        help="balance straight on along the trajectory's start (roll reference 0; path always follows)",
    )
    where = parser.add_mutually_exclusive_group()
    where.add_argument(
        "--scheduler", metavar="ADDRESS", help="run on this Dask scheduler (e.g. tcp://10.0.0.5:8786)"
    )
    where.add_argument("--workers", type=int, metavar="N", help="local processes (default: one per core)")
    parser.add_argument("--json", action="store_true", help="machine-readable output")


def _progress_wanted(args: argparse.Namespace) -> bool:
    return not args.json and sys.stderr.isatty()


class _Progress:
    """A tqdm bar on stderr (simulated seconds, or runs of a sweep), or nothing."""

    def __init__(self, enabled: bool, total: float, desc: str, unit: str = "sim s") -> None:
        self.bar: Any = None
        self.done = 0.0
        self._make: Callable[[], Any] | None = None
        if enabled:
            from tqdm import tqdm

            # made at the first report: a sweep forks its workers before it reports, and the
            # bar's monitor thread should not be running in the process being forked
            self._make = lambda: tqdm(total=round(total, 3), desc=desc, unit=unit, file=sys.stderr, leave=False)

    def to(self, t_s: float) -> None:
        if self.bar is None and self._make is not None:
            self.bar, self._make = self._make(), None
        if self.bar is not None and t_s - self.done >= 0.1:
            self.bar.update(round(t_s - self.done, 3))
            self.done = t_s

    def of(self, done: float, total: float) -> None:
        """``core.sweep.Progress``: ``done`` of ``total`` so far."""
        if self.bar is None and self._make is not None:
            self.bar, self._make = self._make(), None
        if self.bar is not None and self.bar.total != round(total, 3):
            self.bar.total = round(total, 3)
            self.bar.refresh()
        self.to(done)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _load(path: str) -> Any:
    try:
        return load_config(path)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return None


def _sim(args: argparse.Namespace) -> int:
    from core.closedloop import run_closed_loop, with_overrides

    config = _load(args.config)
    if config is None:
        return 2
    lean = config.vehicle.kind in LEAN_STEER_KINDS
    if config.vehicle.kind not in (*LEAN_STEER_KINDS, "segway"):
        print(f"error: a {config.vehicle.kind} has no simulator (it is an analysis model)", file=sys.stderr)
        return 2
    if lean and args.initial_pitch_deg is not None:
        print("error: --initial-pitch-deg is for the segway; use --initial-roll-deg", file=sys.stderr)
        return 2
    if not lean and (args.initial_roll_deg is not None or args.trajectory is not None
                     or args.trajectory_file is not None):
        print("error: --initial-roll-deg and --trajectory are for lean-steer vehicles", file=sys.stderr)
        return 2
    if args.trajectory_file is not None:
        from core.autobike.errors import AutobikeFileError
        from core.autobike.trajectory_file import read_trajectory_csv

        try:
            table = read_trajectory_csv(args.trajectory_file)
        except AutobikeFileError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        for warning in table.warnings:
            print(f"warning: {args.trajectory_file}: {warning}", file=sys.stderr)
        if args.speed is None:
            args.speed = table.reference_speed_m_s  # Vref (the file's rows all carry the same)
        shape = {"kind": "table", "file": str(args.trajectory_file.resolve())}
        try:
            config = with_overrides(config, updates={"trajectory.shape": shape})
        except (ConfigError, ValueError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
    if args.duration <= 0 or not math.isfinite(args.duration):
        print("error: --duration must be positive", file=sys.stderr)
        return 2
    try:
        config = with_overrides(config, controller=args.controller, trajectory=args.trajectory, speed_m_s=args.speed)
    except (ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    progress = _Progress(_progress_wanted(args), args.duration, "sim")
    try:
        result = run_closed_loop(
            config,
            duration_s=args.duration,
            speed_m_s=args.speed,
            initial_roll_deg=args.initial_roll_deg or 0.0,
            initial_pitch_deg=args.initial_pitch_deg or 0.0,
            seed=args.seed,
            follow_trajectory=args.follow,
            record=args.out,
            progress=progress.to,
        )
    except (RuntimeError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    finally:
        progress.close()
    data = result.metrics.as_json()
    if args.json:
        print(json.dumps(data))
    else:
        m = result.metrics
        print(f"{config.name}: {m.controller}, {m.duration_s:g} s simulated in {result.wall_time_s:.2f} s")
        for key, value in data.items():
            print(f"  {key:22s} {value}")
        if result.recorded_to is not None:
            print(f"  recorded to            {result.recorded_to}")
    return 0


def _floats(text: str, name: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"{name}: not a comma-separated list of numbers: {text!r}") from None
    if not values or not all(math.isfinite(v) for v in values):
        raise ValueError(f"{name}: give at least one finite number")
    return values


def speed_range(start: float, stop: float, step: float) -> list[float]:
    """start, start + step, ... up to stop (included when it falls on a step, to 1e-9)."""
    if step <= 0 or not all(math.isfinite(v) for v in (start, stop, step)) or stop < start:
        raise ValueError("need --from <= --to and a positive --step")
    n = math.floor((stop - start) / step + 1e-9)
    return [round(start + i * step, 9) for i in range(n + 1)]


def _config_for_sweep(path: str, lean_only: bool) -> Any:
    config = _load(path)
    if config is None:
        return None
    if config.vehicle.kind not in (*LEAN_STEER_KINDS, "segway"):
        print(f"error: a {config.vehicle.kind} has no simulator (it is an analysis model)", file=sys.stderr)
        return None
    if lean_only and config.vehicle.kind not in LEAN_STEER_KINDS:
        print("error: gain sweeps are for the lean-steer balancing controllers", file=sys.stderr)
        return None
    return config


def _run_sweep(
    args: argparse.Namespace, config: Any, speeds: list[float], kp: list[float] | None, kd: list[float] | None
) -> list[Any] | None:
    from core.sweep import sweep

    if args.duration <= 0 or not math.isfinite(args.duration):
        print("error: --duration must be positive", file=sys.stderr)
        return None
    if not math.isfinite(args.push_deg) or abs(args.push_deg) > 20.0:
        print("error: --push-deg must be a finite angle within +-20 deg", file=sys.stderr)
        return None
    if args.workers is not None and args.workers < 1:
        print("error: --workers must be at least 1", file=sys.stderr)
        return None
    scenarios = len(speeds) * (len(kp) if kp else 1) * (len(kd) if kd else 1)
    if args.ideal:
        progress = _Progress(_progress_wanted(args), args.duration, f"sweep, ideal ({scenarios} scenarios)")
    else:
        progress = _Progress(_progress_wanted(args), 2 * scenarios, f"sweep ({scenarios} scenarios x 2)", "run")
    hook: Callable[[float, float], None] = progress.of
    try:
        return sweep(
            config,
            speeds,
            kp=kp,
            kd=kd,
            duration_s=args.duration,
            initial_angle_deg=args.push_deg,
            ideal=args.ideal,
            follow=args.follow,
            seed=args.seed,
            scheduler=args.scheduler,
            workers=args.workers,
            progress=hook,
        )
    except (OSError, TimeoutError) as exc:
        where = f"the Dask scheduler at {args.scheduler}" if args.scheduler else "the local workers"
        print(f"error: {where}: {exc}", file=sys.stderr)
        return None
    finally:
        progress.close()


def _mode(args: argparse.Namespace) -> str:
    return "ideal (true-state batch)" if args.ideal else "full cycle"


def _sweep_speed(args: argparse.Namespace) -> int:
    from core.sweep import min_stable_speed

    try:
        speeds = speed_range(args.start, args.stop, args.step)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    config = _config_for_sweep(args.config, lean_only=False)
    if config is None:
        return 2
    outcomes = _run_sweep(args, config, speeds, None, None)
    if outcomes is None:
        return 2
    vmin = min_stable_speed(outcomes)
    if args.json:
        print(
            json.dumps(
                {
                    "speeds": [{k: v for k, v in o.as_json().items() if k not in ("kp", "kd")} for o in outcomes],
                    "min_stable_speed_m_s": vmin,
                }
            )
        )
    else:
        print(f"{config.name}: {config.control.active}, {_mode(args)}, {args.duration:g} s per speed")
        for o in outcomes:
            verdict = "stable" if o.stable else ("fell" if o.fell else "unstable")
            print(f"  {o.speed_m_s:7.3f} m/s  {verdict:9s} max |angle| {o.max_abs_angle_deg:6.2f} deg")
        print(f"minimum stable speed: {'none in range' if vmin is None else f'{vmin:g} m/s'}")
        if max(speeds) > config.safety.max_speed_m_s:
            print(
                f"note: above safety.max_speed_m_s = {config.safety.max_speed_m_s:g} m/s each scenario ran with"
                " the limit raised to its speed"
            )
    return 0


def _sweep_gains(args: argparse.Namespace) -> int:
    try:
        kp, kd = _floats(args.kp, "--kp"), _floats(args.kd, "--kd")
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if not math.isfinite(args.speed) or args.speed <= 0:
        print("error: --speed must be positive", file=sys.stderr)
        return 2
    config = _config_for_sweep(args.config, lean_only=True)
    if config is None:
        return 2
    outcomes = _run_sweep(args, config, [args.speed], kp, kd)
    if outcomes is None:
        return 2
    if args.json:
        print(
            json.dumps(
                {
                    "speed_m_s": args.speed,
                    "controller": config.control.active,
                    "grid": [{k: v for k, v in o.as_json().items() if k != "speed_m_s"} for o in outcomes],
                }
            )
        )
    else:
        print(
            f"{config.name}: {config.control.active} at {args.speed:g} m/s, {_mode(args)}"
            " (rows kp, columns kd; S stable, F fell, u unstable)"
        )
        print("  kp \\ kd " + "".join(f"{d:>8g}" for d in kd))
        for a in kp:
            row = [o for o in outcomes if o.kp == a]
            print(f"  {a:8g} " + "".join(f"{('S' if o.stable else ('F' if o.fell else 'u')):>8s}" for o in row))
    return 0
