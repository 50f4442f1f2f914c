"""ASAC 2011 (S0) figs. 8-11 reproduced: on the model with its state (as S0 simulated), and
closed loop on the device-level simulator with the pitch filter on its IMU.

Fig. 8-9: from theta0 = 10 and 20 deg both controllers bring pitch and position back;
backstepping settles faster and overshoots less. On the model both orderings hold; on the
simulator, with sensor noise, gyro bias and the filter's start-up transient, backstepping
always overshoots less, but a pole-placement run whose slow position hump stays inside the
5 % band at 10 deg can count as settled sooner, so there settling is compared at 20 deg. Fig. 10-11: backstepping tracks
theta_ref = 18 and -20 deg. Plots of S0 span 8 s; figs. 8-9 run 12 s here, for the
position to come back under the slow outer loop as well.

The backstepping outer loop (pitch reference from position and speed) is off in
``configs/segway.yaml`` (S0 gives none: backstepping alone would leave the vehicle rolling
off at the speed it caught itself with); here it is position_kp = 0.03 rad/m, velocity_kp =
0.1 rad s/m (our design: slow enough to leave the pitch loop its speed, docs/control.md).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from core.closedloop import ClosedLoopResult, run_closed_loop, settling_and_overshoot, with_overrides
from core.config import load_config
from core.control.segway import (
    BacksteppingGains,
    backstepping_step,
    pitch_reference,
    pole_placement_gain,
    pole_placement_torque,
)
from core.models.segway import SegwayParams
from core.sim.batch import simulate_batch

BASE = load_config(Path(__file__).parents[3] / "configs" / "segway.yaml")
OUTER = {"control.backstepping.position_kp": 0.03, "control.backstepping.velocity_kp": 0.1}
# The runs go through the supervisor's start checks, as on the vehicle. S0 lets its vehicle go
# at theta0 = 20 deg, beyond the configured start limit (10 deg), which refuses that start; the
# experiment needs the limit widened to S0's own limit of balance, 25 deg (max_pitch_deg).
START_FROM_S0 = {"safety.start_max_pitch_deg": 25.0}


def run(controller: str, theta0: float, duration: float = 12.0) -> ClosedLoopResult:
    cfg = with_overrides(BASE, controller=controller, updates={**OUTER, **START_FROM_S0})
    return run_closed_loop(cfg, duration_s=duration, initial_pitch_deg=theta0, seed=1)


def model_run(controller: str, theta0: float) -> tuple[np.ndarray, np.ndarray]:
    """(t, state (K, 4)) of S0's model under a controller fed the true state, 8 s."""
    params = SegwayParams.from_config(BASE)
    assert BASE.control.pole_placement is not None and BASE.control.backstepping is not None
    K = pole_placement_gain(params, BASE.control.pole_placement)
    gains = BacksteppingGains(
        k1=BASE.control.backstepping.k1,
        k2=BASE.control.backstepping.k2,
        c1=BASE.control.backstepping.c1,
        position_kp=0.03,
        velocity_kp=0.1,
        max_pitch_ref_rad=np.radians(20.0),
    )
    z1 = np.zeros(1)
    period = BASE.tasks.control_period_s

    def ctrl(t: float, x: np.ndarray) -> np.ndarray:
        nonlocal z1
        if controller == "pole-placement":
            c = pole_placement_torque(x, np.zeros(4), K)
        else:
            ref = pitch_reference(0.0, x[:, 2], 0.0, x[:, 3], gains)
            z1, c = backstepping_step(z1, x[:, 0], x[:, 1], ref, period, gains, params)
        return np.clip(c, -300.0, 300.0)[:, None]

    x0 = np.array([[np.radians(theta0), 0.0, 0.0, 0.0]])
    res = simulate_batch("segway-s0", params, x0, ctrl, duration_s=8.0, dt_s=1e-3, control_period_s=period)
    return res.t_s, res.x[:, 0, :]


@pytest.mark.parametrize("theta0", [10.0, 20.0])
def test_figs_8_9_on_the_model(theta0: float) -> None:
    out = {}
    for c in ("pole-placement", "backstepping"):
        t, x = model_run(c, theta0)
        assert abs(np.degrees(x[-1, 0])) < 0.05 * theta0
        assert abs(x[-1, 2]) < 0.25 * np.max(np.abs(x[:, 2]))
        out[c] = settling_and_overshoot(t, x[:, 0])
    print(f"\nmodel, theta0 {theta0:g} deg: (settling s, overshoot deg) {out}")
    assert out["backstepping"][0] < out["pole-placement"][0]
    assert out["backstepping"][1] < out["pole-placement"][1]


@pytest.mark.parametrize("theta0", [10.0, 20.0])
def test_figs_8_9_on_the_simulator(theta0: float) -> None:
    pp, bs = run("pole-placement", theta0), run("backstepping", theta0)
    for r in (pp, bs):
        tr = r.trace
        pitch = np.degrees(tr.array("pitch_rad"))
        x = tr.array("x_m")
        assert not r.metrics.fell
        assert np.max(np.abs(pitch[-100:])) < 0.05 * theta0 + 0.2  # pitch back within 5 %
        # position back toward zero: under a quarter of its largest excursion
        assert abs(x[-1]) < 0.25 * np.max(np.abs(x))
    print(
        f"\ntheta0 {theta0:g} deg: pole placement settles {pp.metrics.settling_time_s:.2f} s, overshoot "
        f"{pp.metrics.overshoot_deg:.2f} deg; backstepping {bs.metrics.settling_time_s:.2f} s, "
        f"{bs.metrics.overshoot_deg:.2f} deg"
    )
    assert bs.metrics.overshoot_deg < pp.metrics.overshoot_deg
    if theta0 >= 20.0:
        assert bs.metrics.settling_time_s < pp.metrics.settling_time_s


@pytest.mark.parametrize("theta_ref", [18.0, -20.0])
def test_figs_10_11_backstepping_tracks_the_pitch_reference(theta_ref: float) -> None:
    cfg = with_overrides(BASE, controller="backstepping", updates={"safety.max_speed_m_s": 15.0})
    r = run_closed_loop(cfg, duration_s=8.0, pitch_ref_deg=theta_ref, seed=1)
    t = np.asarray(r.trace.t_s)
    pitch = np.degrees(r.trace.array("pitch_rad"))
    assert not r.metrics.fell
    # within 1 deg of the reference over the second half (the pitch filter's own error)
    assert np.max(np.abs(pitch[t > 4.0] - theta_ref)) < 1.0
    settle, _ = settling_and_overshoot(t, np.radians(pitch - theta_ref))
    assert settle < 3.0
    # leaning forward drives forward, leaning back drives backward
    assert np.sign(r.trace.truth[-1].speed_m_s) == np.sign(theta_ref)
