"""Stop with catch (lean-steer): the stop holds the catch speed, the operator catches, the vehicle ends upright.

The real cycle on the simulated e-scooter (``Runtime``, thread isolation, a stepped clock
so that simulated seconds pass quickly); the simulator's catch holds the scooter upright
as a person does in the thesis' tests.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest
from runtime_testkit import escooter_config, wait_until

from core.control.pipeline import PipelineOutput
from core.messages import (
    ControllerInternals,
    DriveCommand,
    ImuSample,
    LeanSteerEstimate,
    SimTruth,
    SteeringCommand,
    SupervisorState,
    SupervisorStatus,
)
from core.runtime.api import Refused
from core.runtime.loop import SteppedClock
from core.runtime.runtime import Runtime
from core.runtime.supervisor import Supervisor
from core.sim.drivers import build_sim_drivers, world_of

S = SupervisorState
CRUISE_M_S = 2.8


def _status(rt: Runtime) -> SupervisorStatus:
    msg = rt.bus.latest_message("/supervisor/state")
    assert isinstance(msg, SupervisorStatus)
    return msg


def _truth(rt: Runtime) -> SimTruth:
    msg = rt.bus.latest_message("/sim/truth")
    assert isinstance(msg, SimTruth)
    return msg


def _sim_wait(rt: Runtime, seconds: float) -> None:
    t_end = rt.now() + seconds
    wait_until(lambda: rt.now() >= t_end, timeout_s=60.0, what=f"{seconds} s of simulated time")


def _running_then_stopped(rt: Runtime) -> None:
    rt.wait_for_state([S.READY], timeout_s=30.0)
    for _ in range(200):
        try:
            rt.start_run(speed_m_s=CRUISE_M_S)
            break
        except Refused:
            _sim_wait(rt, 0.05)
    assert _status(rt).state == S.RUNNING
    _sim_wait(rt, 6.0)
    assert _status(rt).state == S.RUNNING, _status(rt).reason
    rt.stop_run()


@pytest.fixture
def runtime(tmp_path: Path) -> Runtime:
    config = escooter_config()
    rt = Runtime(config, data_dir=tmp_path, drivers=build_sim_drivers, isolation="thread",
                 clock=SteppedClock(), record=False, fsync=False)
    rt.start()
    yield rt  # type: ignore[misc]
    rt.stop()


def test_a_stop_holds_the_catch_speed_until_the_catch_and_ends_upright(runtime: Runtime) -> None:
    rt = runtime
    catch_speed = rt.config.safety.catch_speed_m_s
    with pytest.raises(Refused, match="no stop is waiting"):
        rt.catch_vehicle("test")
    _running_then_stopped(rt)
    wait_until(lambda: _status(rt).awaiting_catch, timeout_s=60.0, what="awaiting_catch")
    assert _status(rt).state == S.STOPPING
    assert any("catch the scooter" in e.reason for e in rt.events())
    # nobody catches yet: it keeps balancing at the catch speed (no stop timeout)
    _sim_wait(rt, 15.0)
    st, truth = _status(rt), _truth(rt)
    assert st.state == S.STOPPING and st.awaiting_catch, st.reason
    assert not truth.fallen
    assert abs(truth.speed_m_s - catch_speed) < 0.3  # the PI holds it (0.2 m/s estimate band + noise)
    rt.catch_vehicle("test")
    rt.wait_for_state([S.READY], timeout_s=30.0)
    assert "caught" in _status(rt).reason
    assert not _status(rt).awaiting_catch
    _sim_wait(rt, 5.0)  # drive cut: it rolls to rest, held upright
    truth = _truth(rt)
    assert not truth.fallen
    assert abs(truth.roll_rad) < math.radians(1.0)
    assert abs(truth.steer_rad) < math.radians(2.0)  # centred before the actuators were released
    assert abs(truth.speed_m_s) < catch_speed
    cmds = [e for e in rt.events() if "caught by the operator" in e.reason]
    assert [e.source for e in cmds][:1] == ["test"]


def test_an_estop_wins_over_a_stop_waiting_for_the_catch(runtime: Runtime) -> None:
    rt = runtime
    _running_then_stopped(rt)
    wait_until(lambda: _status(rt).awaiting_catch, timeout_s=60.0, what="awaiting_catch")
    rt.estop("test e-stop", "test")
    rt.wait_for_state([S.ESTOP], timeout_s=30.0)
    assert not _status(rt).awaiting_catch
    with pytest.raises(Refused, match="no stop is waiting"):
        rt.catch_vehicle("test")


def test_the_simulated_catch_holds_the_scooter_upright(tmp_path: Path) -> None:
    config = escooter_config()
    drivers = build_sim_drivers(config)
    world = world_of(drivers)
    plant = world.plant
    plant.x[3], plant.x[6] = math.radians(5.0), 2.0  # leaning, rolling
    plant.held = False
    world.catch()
    for k in range(1, 3001):
        world.advance_to(k * 0.001)
    truth = world.truth()
    assert not truth.fallen and truth.roll_rad == 0.0
    assert truth.speed_m_s < 2.0  # rolling resistance slows it while held


# --------------------------------------------------------------------------- the supervisor alone


def _sup_running() -> Supervisor:
    sup = Supervisor(escooter_config(), roles=("imu",))
    sup.boot(0.0)
    _cycle(sup, 0.01)
    sup.start(0.01, 2.5)
    return sup


def _out(t: float, *, at_catch: bool = False, standstill: bool = False, speed: float = 2.0) -> PipelineOutput:
    est = LeanSteerEstimate(t_s=t, x_m=0.0, y_m=0.0, yaw_rad=0.0, roll_rad=0.0, roll_rate_rad_s=0.0,
                            steer_rad=0.0, speed_m_s=speed, covariance_diag=(0.1,) * 7)
    return PipelineOutput(SteeringCommand(t_s=t, steer_rate_rad_s=0.0, enabled=True),
                          DriveCommand(t_s=t, mode="current", value=0.0), None, est,
                          ControllerInternals(t_s=t, controller="test"), standstill, at_catch)


def _cycle(sup: Supervisor, t: float, **out: Any) -> None:
    imu = ImuSample(t_s=t, gyro_rad_s=(0.0, 0.0, 0.0), accel_m_s2=(0.0, 0.0, 9.81))
    sup.check_readings(t, {"imu": imu}, {})
    sup.check_cycle(t, 0)
    sup.check_output(t, _out(t, **out))


def test_supervisor_waits_for_the_catch_without_the_stop_timeout() -> None:
    sup = _sup_running()
    sup.stop(1.0)
    assert sup.mode == "stop" and not sup.awaiting_catch
    with pytest.raises(Refused, match="not holding the catch speed"):
        sup.catch(1.0)
    _cycle(sup, 1.01)
    assert not sup.awaiting_catch  # still braking toward the catch speed
    _cycle(sup, 2.0, at_catch=True)
    assert sup.awaiting_catch and sup.status(2.0).awaiting_catch and sup.state == S.STOPPING
    t = 2.0
    wait = sup.config.safety.catch_wait_s
    assert wait > 6.0 / sup.config.safety.stop_decel_m_s2 + 3.0 + 10.0
    while t < 2.0 + wait - 1.0:  # far past v_max / decel + 3 s: no stop timeout while waiting
        t += 1.0
        _cycle(sup, t, at_catch=True)
    assert sup.state == S.STOPPING and sup.awaiting_catch
    sup.catch(t, "op")
    assert sup.mode == "catch" and not sup.awaiting_catch and sup.actuators_wanted
    _cycle(sup, t + 0.01)
    assert sup.state == S.STOPPING  # centring
    _cycle(sup, t + 0.02, standstill=True)
    assert sup.state == S.READY and "steering centred" in sup.reason and not sup.actuators_wanted


def test_supervisor_ends_a_catch_wait_nobody_confirms() -> None:
    sup = _sup_running()
    sup.stop(1.0)
    _cycle(sup, 2.0, at_catch=True)
    assert sup.awaiting_catch
    wait = sup.config.safety.catch_wait_s
    _cycle(sup, 2.0 + wait - 0.01, at_catch=True)
    assert sup.state == S.STOPPING and sup.awaiting_catch
    _cycle(sup, 2.0 + wait + 0.01, at_catch=True)
    assert sup.state == S.ESTOP and sup.stop_category == 1 and "nobody caught" in sup.reason
    assert not sup.awaiting_catch


def test_supervisor_cuts_when_the_steering_does_not_centre() -> None:
    sup = _sup_running()
    sup.stop(1.0)
    _cycle(sup, 1.5, at_catch=True)
    sup.catch(1.5)
    _cycle(sup, 3.0)
    assert sup.state == S.STOPPING
    _cycle(sup, 1.5 + 3.1)
    assert sup.state == S.ESTOP and sup.stop_category == 0 and "did not centre" in sup.reason


def test_supervisor_estop_wins_while_waiting_and_clears_the_catch() -> None:
    sup = _sup_running()
    sup.stop(1.0)
    _cycle(sup, 1.5, at_catch=True)
    assert sup.awaiting_catch
    sup.estop("button", "test")
    assert sup.service_estop(1.6)
    assert sup.state == S.ESTOP and sup.mode == "estop" and not sup.awaiting_catch
    with pytest.raises(Refused):
        sup.catch(1.7)
