"""The supervisor's drive health monitors (battery cut-off, temperatures) and the simulated VESC's health."""

from __future__ import annotations

from typing import Any

import pytest
from runtime_testkit import escooter_config

from core.messages import DriveReading, SupervisorEvent, SupervisorState
from core.runtime.supervisor import BATTERY_STOP_PERSIST_S, Supervisor
from core.runtime.topics import drive_health
from core.sim.drivers import build_sim_drivers
from core.sim.scenarios import DriveCondition, Scenario

S = SupervisorState


def limited() -> Any:
    cfg = escooter_config()
    assert cfg.motors.drive is not None
    drive = cfg.motors.drive.model_copy(update={
        "battery_cut_start_v": 34.0, "battery_cut_end_v": 30.0,
        "fet_temp_start_c": 85.0, "fet_temp_end_c": 100.0, "motor_temp_start_c": 90.0, "motor_temp_end_c": 120.0,
    })
    return cfg.model_copy(update={"motors": cfg.motors.model_copy(update={"drive": drive})})


def reading(t: float, volts: float = 36.0, fet: float | None = 30.0, motor: float | None = 25.0) -> DriveReading:
    return DriveReading(t_s=t, erpm=0.0, wheel_speed_rad_s=0.0, motor_current_a=1.0, input_voltage_v=volts,
                        input_current_a=0.5, fet_temp_c=fet, motor_temp_c=motor)


def supervisor() -> tuple[Supervisor, list[SupervisorEvent], list[str]]:
    events: list[SupervisorEvent] = []
    warnings: list[str] = []
    sup = Supervisor(limited(), roles=("drive",), emit=events.append, warn=warnings.append)
    sup.boot(0.0)
    sup.state = S.RUNNING  # the start checks are tested elsewhere; here only the monitors
    return sup, events, warnings


def test_below_the_cut_off_start_warns_once_per_excursion() -> None:
    sup, _, warnings = supervisor()
    for i in range(10):
        sup.check_drive_limits(i * 0.01, reading(i * 0.01, volts=33.5))
    assert sup.state == S.RUNNING
    assert len(warnings) == 1 and warnings[0].startswith("battery low: input voltage 33.5 V below the cut-off start 34")
    sup.check_drive_limits(0.2, reading(0.2, volts=34.2))  # within the hysteresis: no new warning later
    sup.check_drive_limits(0.3, reading(0.3, volts=33.9))
    assert len(warnings) == 1
    sup.check_drive_limits(0.4, reading(0.4, volts=35.0))  # recovered
    sup.check_drive_limits(0.5, reading(0.5, volts=33.9))
    assert len(warnings) == 2


def test_below_the_cut_off_end_stops_the_run_once_it_persists() -> None:
    sup, events, _ = supervisor()
    sup.check_drive_limits(1.0, reading(1.0, volts=29.0))  # a current surge sags the pack for a moment
    sup.check_drive_limits(1.1, reading(1.1, volts=31.0))
    assert sup.state == S.RUNNING
    t0 = 1.2
    t = t0
    while sup.state == S.RUNNING:
        sup.check_drive_limits(t, reading(t, volts=29.5))
        t += 0.01
        assert t < t0 + 2 * BATTERY_STOP_PERSIST_S
    assert t - 0.01 == pytest.approx(t0 + BATTERY_STOP_PERSIST_S, abs=0.011)
    assert sup.state == S.STOPPING and sup.stop_category == 2
    assert events[-1].reason == "battery: input voltage 29.5 V below the cut-off end 30 V"
    assert events[-1].source == "monitor:battery"
    sup.readings.drive = reading(t, volts=29.5)
    assert sup.drive_limit_problems() == ["battery: input voltage 29.5 V below the cut-off end 30 V"]


@pytest.mark.parametrize(("fet", "motor", "source"), [(100.0, 25.0, "monitor:fet_temperature"),
                                                      (30.0, 121.0, "monitor:motor_temperature")])
def test_temperatures_warn_past_their_start_and_stop_at_their_end(fet: float, motor: float, source: str) -> None:
    sup, events, warnings = supervisor()
    sup.check_drive_limits(0.0, reading(0.0, fet=86.0, motor=91.0))
    assert sup.state == S.RUNNING and len(warnings) == 2  # both past their start
    assert "FET temperature 86.0 degC past its limit start 85" in warnings[0]
    sup.check_drive_limits(0.01, reading(0.01, fet=fet, motor=motor))
    assert sup.state == S.STOPPING and events[-1].source == source
    assert events[-1].reason.startswith("temperature: ")
    sup.readings.drive = reading(0.01, fet=fet, motor=motor)
    assert any(p.startswith("temperature: ") for p in sup.drive_limit_problems())


def test_no_limits_configured_means_no_monitor() -> None:
    events: list[SupervisorEvent] = []
    warnings: list[str] = []
    cfg = escooter_config()
    assert cfg.motors.drive is not None
    limits = ("battery_cut_start_v", "battery_cut_end_v", "fet_temp_start_c", "fet_temp_end_c",
              "motor_temp_start_c", "motor_temp_end_c")
    drive = cfg.motors.drive.model_copy(update=dict.fromkeys(limits))
    cfg = cfg.model_copy(update={"motors": cfg.motors.model_copy(update={"drive": drive})})
    sup = Supervisor(cfg, roles=("drive",), emit=events.append, warn=warnings.append)
    sup.boot(0.0)
    sup.state = S.RUNNING
    sup.check_drive_limits(0.0, reading(0.0, volts=5.0, fet=140.0, motor=190.0))
    assert sup.state == S.RUNNING and warnings == []


def test_drive_health_names_the_fault_and_keeps_missing_temperatures_missing() -> None:
    r = reading(2.0, fet=None, motor=None).model_copy(update={"fault_code": 5})
    h = drive_health(r)
    assert h is not None
    assert drive_health(r.model_copy(update={"input_voltage_v": float("nan")})) is None
    assert (h.t_s, h.fault_code, h.fault_name, h.fet_temp_c, h.input_current_a) == (2.0, 5, "OVER_TEMP_FET", None, 0.5)


def test_the_simulated_vesc_drains_its_battery_and_heats_up_as_the_scenario_says() -> None:
    cfg = escooter_config()
    cond = DriveCondition(battery_v=36.0, battery_drain_v_s=2.0, fet_temp_c=40.0, temp_rise_c_s=10.0)
    drivers = build_sim_drivers(cfg, seed=1, scenario=Scenario(drive=cond))
    drive = drivers.drive
    assert drive is not None
    drive.open()
    first = drive.read(0.0)
    later = drive.read(3.0)  # the simulated drivers advance the world to the time they are read at
    assert first is not None and later is not None
    assert first.input_voltage_v == pytest.approx(36.0, abs=0.3)
    assert later.input_voltage_v == pytest.approx(30.0, abs=0.3)
    assert first.fet_temp_c == pytest.approx(40.0) and later.fet_temp_c == pytest.approx(70.0)
    assert later.motor_temp_c == pytest.approx(55.0) and later.input_current_a is not None


def test_a_draining_simulated_battery_stops_a_closed_loop_run_with_battery() -> None:
    from core.closedloop import run_closed_loop

    cfg = escooter_config()  # the shipped limits: cut-off start 34 V, end 30 V
    # 36 V, losing 1 V/s: below the start at about 2 s (warns), below the end at about 6 s
    scenario = Scenario(drive=DriveCondition(battery_v=36.0, battery_drain_v_s=1.0))
    result = run_closed_loop(cfg, duration_s=10.0, speed_m_s=2.5, seed=3, scenario=scenario)
    m = result.metrics
    assert m.stop_reason is not None and m.stop_reason.startswith("battery: input voltage"), m.stop_reason
    assert m.stop_state == "STOPPING"
    warnings = [e.reason for e in result.events if e.previous == e.state]
    assert any(w.startswith("battery low: input voltage") for w in warnings), warnings


def test_the_configs_simulation_battery_sets_the_runtimes_simulated_vesc() -> None:
    """``simulation.battery_v`` / ``battery_drain_v_s``: how ``serve`` gets a low or draining pack."""
    cfg = escooter_config()
    default = Scenario.for_runtime(cfg).drive
    assert default == DriveCondition()  # unset: a charged pack, as before
    sim = cfg.simulation.model_copy(update={"battery_v": 32.0, "battery_drain_v_s": 0.5})
    low = cfg.model_copy(update={"simulation": sim})
    scenario = Scenario.for_runtime(low)
    assert (scenario.drive.battery_v, scenario.drive.battery_drain_v_s) == (32.0, 0.5)
    assert scenario.held and scenario.catch_below_speed_m_s == Scenario.for_runtime(cfg).catch_below_speed_m_s
    drive = build_sim_drivers(low, seed=1).drive  # no scenario given: the runtime's
    assert drive is not None
    drive.open()
    first, later = drive.read(0.0), drive.read(4.0)
    assert first is not None and later is not None
    assert first.input_voltage_v == pytest.approx(32.0, abs=0.3)
    assert later.input_voltage_v == pytest.approx(30.0, abs=0.3)


def test_the_simulation_battery_fields_refuse_nonsense() -> None:
    from pydantic import ValidationError

    from core.config import SimulationConfig

    for bad in ({"battery_v": -1.0}, {"battery_drain_v_s": -0.1}, {"battery_v": "32"}):
        with pytest.raises(ValidationError):
            SimulationConfig.model_validate(bad)
