"""One cycle: ``sim`` (run_closed_loop on core.runtime.offline) and the real-time loop give the same messages.

The same scenario runs twice: through ``run_closed_loop`` (recorded with ``record=``, read
back from the MCAP file) and through ``ControlLoop.run()`` (the real-time run path, on a
``SteppedClock``) with a link of this test's own that delivers the same operator requests
at the same loop times. Every message the two publish before the offline run ends must be
equal, byte for byte as JSON: sensor readings, estimates, controller internals, actuator
commands, loop cycles, the ground truth, and the supervisor's transitions.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pytest
from runtime_testkit import REPO

from core.closedloop import (
    assume_gyro_calibration,
    run_closed_loop,
    start_script,
    with_overrides,
)
from core.config import ScooterdeckConfig, load_config
from core.control.pipelines import make_pipeline
from core.messages import SupervisorState
from core.runtime.bus import TopicBus
from core.runtime.link import BusOutbox, LocalLink
from core.runtime.loop import DUE_EPS_S, ControlLoop, Request, SteppedClock
from core.runtime.offline import Scripted, Subscriber, run_offline
from core.sim import Scenario, build_sim_drivers

S = SupervisorState
COMPARED = (
    "/imu", "/gnss", "/steering", "/drive", "/wheels", "/estop_input", "/estimate", "/controller",
    "/cmd/steering", "/cmd/drive", "/cmd/wheels", "/operator", "/loop/cycle", "/sim/truth",
)


class TimedLink(LocalLink):
    """A link of this test's own: each request handed to the control cycle at its loop time.

    An e-stop at t goes into the latch one control period earlier (after that cycle read
    it), so the cycle at t is the first to act on it, as a press just before t would be.
    """

    def __init__(self, clock: SteppedClock, script: Sequence[Scripted], period_s: float) -> None:
        super().__init__()
        self.clock = clock
        self.period_s = period_s
        self.items = sorted(script, key=lambda s: s.t_s)
        self.answers: list[tuple[str, bool]] = []

    def requests(self) -> Sequence[Request]:
        now = self.clock.now()
        out: list[Request] = []
        for item in list(self.items):
            due = item.t_s - (self.period_s if item.kind == "estop" else 0.0)
            if due > now + DUE_EPS_S:
                continue
            self.items.remove(item)
            if item.kind == "estop":
                self.latch.request(item.args["reason"], item.args["source"])
            else:
                out.append(Request(item.kind, dict(item.args),
                                   lambda ok, v, k=item.kind: self.answers.append((k, ok))))
        return out


def realtime_messages(
    config: ScooterdeckConfig, scenario: Scenario, seed: int, script: Sequence[Scripted], duration_s: float
) -> list[tuple[str, bytes]]:
    """(topic, JSON) of everything ControlLoop.run() published, in order."""
    clock = SteppedClock()
    link = TimedLink(clock, script, config.tasks.control_period_s)
    bus = TopicBus()
    tap = bus.tap(maxlen=2_000_000)
    loop = ControlLoop(config, build_sim_drivers(config, seed=seed, scenario=scenario), make_pipeline(config),
                       link=link, outbox=BusOutbox(bus, 0), clock=clock)
    loop.open_drivers()
    loop.boot()
    loop.run(duration_s=duration_s)
    loop.close_drivers()
    assert all(ok for _, ok in link.answers), link.answers
    return [(env.topic, env.json) for env in tap.drain()]


def recorded(path: Path) -> list[tuple[str, bytes, int]]:
    from mcap.reader import make_reader

    with path.open("rb") as f:
        return [(ch.topic, msg.data, msg.log_time)
                for _, ch, msg in make_reader(f).iter_messages(log_time_order=False)]


def by_topic(messages: list[tuple[str, bytes]], topics: Sequence[str]) -> dict[str, list[bytes]]:
    out: dict[str, list[bytes]] = {t: [] for t in topics}
    for topic, data in messages:
        if topic in out:
            out[topic].append(data)
    return out


def t_of(data: bytes) -> float:
    import json

    return float(json.loads(data)["t_s"])


def transitions(messages: list[tuple[str, bytes]]) -> list[tuple[Any, ...]]:
    import json

    out = []
    for topic, data in messages:
        if topic == "/supervisor/events":
            e = json.loads(data)
            if e["source"] != "offline":  # the offline run's own note of what it assumed
                out.append((e["t_s"], e["previous"], e["state"], e["reason"], e["source"], e["stop_category"]))
    return out


CASES = {
    # the e-scooter from a lean on its circle, then an operator stop: RUNNING -> STOPPING
    "escooter-stop": ("escooter.yaml", {}, {"initial_roll_deg": 3.0, "speed": 3.0}, 3.0, "stop", 1.5),
    # the segway released at 6 deg by pole placement, then an e-stop: RUNNING -> ESTOP, braking
    "segway-estop": ("segway.yaml", {"controller": "pole-placement"}, {"initial_pitch_deg": 6.0, "speed": 0.5},
                     2.0, "estop", 1.0),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_sim_and_the_realtime_loop_publish_the_same_messages(case: str, tmp_path: Path) -> None:
    name, overrides, start, duration, request, t_request = CASES[case]
    cfg = with_overrides(load_config(REPO / "configs" / name), **overrides)
    lean = cfg.is_lean_steer
    if lean:
        scenario = Scenario(name="eq", initial_roll_deg=start["initial_roll_deg"], initial_speed_m_s=start["speed"],
                            initial_yaw_deg=90.0)
    else:
        scenario = Scenario(name="eq", initial_pitch_deg=start["initial_pitch_deg"], held=True,
                            release_on_command=True)
    seed = 11
    out = tmp_path / "sim.mcap"
    res = run_closed_loop(
        cfg, duration_s=duration, speed_m_s=start["speed"], seed=seed, scenario=scenario, record=out,
        mode_at=lambda t: "run" if t < t_request else request,
    )
    sim = recorded(out)
    # the realtime side: the same calibrated config and the same requests at the same times
    calibrated, _ = assume_gyro_calibration(cfg)
    script = start_script(calibrated, speed_m_s=start["speed"], follow_trajectory=lean)
    reason = "mode_at: stop" if request == "stop" else "mode_at: e-stop"
    source = "operator" if request == "stop" else "estop:script"
    script.append(Scripted(t_request, request, {"reason": reason, "source": source}))
    real = realtime_messages(calibrated, scenario, seed, script, duration + 1.0)

    t_end = res.metrics.duration_s
    sim_msgs = [(t, d) for t, d, _ in sim if t in COMPARED and t_of(d) < t_end - 1e-9]
    real_msgs = [(t, d) for t, d in real if t in COMPARED and t_of(d) < t_end - 1e-9]
    a, b = by_topic(sim_msgs, COMPARED), by_topic(real_msgs, COMPARED)
    for topic in COMPARED:
        assert a[topic] == b[topic], f"{topic}: {len(a[topic])} vs {len(b[topic])} messages"
    assert len(a["/estimate"]) >= round(0.9 * t_end / cfg.tasks.control_period_s)
    assert len(a["/cmd/wheels" if not lean else "/cmd/steering"]) > 100
    # the supervisor went the same way, through the start checks and the requested stop
    sim_tr = [e for e in transitions([(t, d) for t, d, _ in sim]) if e[0] < t_end - 1e-9]
    real_tr = [e for e in transitions(real) if e[0] < t_end - 1e-9]
    assert sim_tr == real_tr
    states = [e[2] for e in sim_tr]
    assert states[:2] == ["READY", "RUNNING"]
    assert ("STOPPING" if request == "stop" else "ESTOP") in states
    assert res.metrics.stop_state == ("STOPPING" if request == "stop" else "ESTOP")
    assert res.metrics.stop_reason == reason


def test_scripted_operator_heartbeats_keep_a_served_run_going() -> None:
    cfg, note = assume_gyro_calibration(load_config(REPO / "configs" / "escooter.yaml"))
    assert note is not None and "no gyro calibration" in note

    def run(operator: str | None, heartbeat_s: float) -> Any:
        drivers = build_sim_drivers(cfg, seed=1, scenario=Scenario(initial_speed_m_s=2.5, initial_yaw_deg=90.0))
        states: list[str] = []
        res = run_offline(
            cfg, drivers, make_pipeline(cfg), duration_s=2.0, script=start_script(cfg, speed_m_s=2.5,
                                                                                   follow_trajectory=True),
            require_operator=True, operator=operator, heartbeat_period_s=heartbeat_s,
            subscribers=[Subscriber(["/supervisor/state"], lambda env: states.append(env.message.state))],
        )
        return res, states

    res, states = run("sim-operator", 0.1)
    assert not res.refused and res.first_stop is None  # heartbeats every 0.1 s: the run goes on
    assert states[-1] == S.RUNNING and res.t_end_s == pytest.approx(2.0)
    # heartbeats slower than the 0.5 s timeout: the supervisor's heartbeat monitor stops the run
    res, _ = run("sim-operator", 0.7)
    stop = res.first_stop
    assert stop is not None and stop.source == "monitor:heartbeat" and stop.state == S.ESTOP
    with pytest.raises(ValueError, match="operator"):
        run_offline(cfg, build_sim_drivers(cfg), make_pipeline(cfg), duration_s=1.0, require_operator=True)


def test_a_refused_start_ends_the_run_and_says_why() -> None:
    cfg, _ = assume_gyro_calibration(load_config(REPO / "configs" / "escooter.yaml"))
    res = run_offline(cfg, build_sim_drivers(cfg), make_pipeline(cfg), duration_s=5.0,
                      script=[Scripted(0.02, "start", {"speed_m_s": 50.0})])
    (refusal,) = res.refused
    assert refusal.kind == "start" and "speed 50 m/s outside" in refusal.value
    assert res.t_end_s == pytest.approx(0.02) and res.summary.final_state == "READY"
    # through run_closed_loop: an error with the supervisor's reasons, nothing run
    steep = with_overrides(load_config(REPO / "configs" / "segway.yaml"), controller="pole-placement")
    with pytest.raises(RuntimeError, match=r"refused the start .*\|pitch\| 1\d\.\d deg exceeds the start limit 10"):
        run_closed_loop(steep, duration_s=2.0, initial_pitch_deg=15.0)


def test_the_fall_is_the_supervisor_stop_and_metrics_come_from_the_truth() -> None:
    cfg = load_config(REPO / "configs" / "escooter.yaml")
    res = run_closed_loop(cfg, duration_s=10.0, speed_m_s=0.5, initial_roll_deg=5.0)
    m = res.metrics
    assert m.fell and m.stop_state == "ESTOP" and m.stop_reason is not None and m.stop_reason.startswith("roll ")
    (stop,) = [e for e in res.events if e.source == "monitor:roll"]
    assert m.duration_s == pytest.approx(stop.t_s)  # the run ends at the supervisor's stop
    truth_roll = max(abs(s.roll_rad) for s in res.trace.truth)
    assert m.max_abs_roll_deg == pytest.approx(math.degrees(truth_roll))
    # without stop_when_fallen the run goes on after the stop, actuators released, to the fall
    on = run_closed_loop(cfg, duration_s=4.0, speed_m_s=0.5, initial_roll_deg=5.0, stop_when_fallen=False)
    assert on.metrics.fell and on.metrics.duration_s == pytest.approx(4.0)
    assert on.trace.truth[-1].fallen
