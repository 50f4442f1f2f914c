"""S1 (Chalmers 2023 thesis) sec. 4.1 and appendix C reproduced with the shipped configs.

- Minimum stable speed (S1 4.1, app. C.1, figs. 26-35): the e-scooter 1.7-1.8 m/s, the red
  bike 2.0 m/s, both up at every speed above, to 8 m/s. ``sweep speed`` from 1 to 8 m/s on
  ``configs/escooter.yaml`` and ``configs/bicycle-red.yaml`` as shipped, asking the thesis'
  question: does the balancing loop hold the vehicle up (``follow=False``: roll reference 0;
  following the trajectory, our path tracker's own roll feedback changes the answer, see
  docs/control.md and ``test_following_the_path_changes_the_boundary``).
  Tolerance, true state: the thesis sampled the speed in 0.1 m/s steps (figs. 28-33: 1.7,
  1.8, 1.9, 2.0), so +-0.1 m/s around its value; and the sweep must sit on the linear
  model's own boundary, from it to two 0.05 m/s steps above (just above the boundary the
  push dies out too slowly for a 20 s run to call it stable). Full cycle: see its test.
- Kp = 1, Kd = 3 at 2.5 m/s on the circle: stays up 60 s (full cycle, following the circle).
- App. C.2, the D sweep at P = 1.3 and 2.5 m/s: which D balance, against "D > 1.4".
- ``sim`` agrees with ``sweep`` at speeds drawn at random (no test names them).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from core.closedloop import run_closed_loop, with_overrides
from core.config import ScooterdeckConfig, load_config
from core.models.leansteer import LeanSteerParams, leansteer_closed_loop_matrix
from core.sweep import SweepOutcome, min_stable_speed, sweep
from scooterdeck.cli import main

CONFIGS = Path(__file__).parents[3] / "configs"
THESIS_CASCADE = {
    "control.roll_tracking.outer_kp": 1.3,
    "control.roll_tracking.inner_kp": 3.0,
    "control.roll_tracking.inner_kd": 0.0,
}
STEP = 0.05
THESIS_VMIN = {"escooter": (1.7, 1.8), "bicycle-red": (2.0, 2.0)}
THESIS_RESOLUTION = 0.1
SPEEDS_1_TO_8 = [round(1.0 + STEP * i, 3) for i in range(141)]


def shipped(name: str) -> ScooterdeckConfig:
    return load_config(CONFIGS / f"{name}.yaml")


def equivalent_pd(cfg: ScooterdeckConfig) -> tuple[float, float]:
    if cfg.control.active == "pd":
        assert cfg.control.balance is not None
        return cfg.control.balance.kp, cfg.control.balance.kd
    rt = cfg.control.roll_tracking
    assert rt is not None
    return rt.outer_kp * rt.inner_kp, rt.inner_kp + rt.inner_kd


def linear_vmin(cfg: ScooterdeckConfig) -> float:
    """The lowest speed from which the linear roll model under the configured law is stable."""
    p = LeanSteerParams.from_config(cfg)
    kp, kd = equivalent_pd(cfg)
    for v in np.arange(0.5, 8.0, 0.001):
        if all(
            np.max(np.linalg.eigvals(leansteer_closed_loop_matrix(u, p, kp, kd)).real) < 0
            for u in (v, v + 0.5, v + 2.0, 8.0)
        ):
            return float(v)
    raise AssertionError("never stable")


def check_vmin(name: str, outcomes: list[SweepOutcome], cfg: ScooterdeckConfig) -> float:
    vmin = min_stable_speed(outcomes)
    assert vmin is not None, name
    low, high = THESIS_VMIN[name]
    assert low - THESIS_RESOLUTION - 1e-9 <= vmin <= high + THESIS_RESOLUTION + 1e-9, (name, vmin)
    linear = linear_vmin(cfg)
    assert linear - 1e-9 <= vmin <= linear + 2 * STEP + 1e-9, (name, vmin, linear)
    above = [o for o in outcomes if o.speed_m_s >= vmin]
    assert above and all(o.stable and not o.fell for o in above)  # up at every speed above, to 8 m/s
    assert max(o.speed_m_s for o in outcomes) == 8.0
    return vmin


@pytest.mark.parametrize("name", ["escooter", "bicycle-red"])
def test_min_stable_speed_true_state(name: str) -> None:
    """``sweep speed --ideal --no-follow`` 1 to 8 m/s in 0.05 m/s steps, shipped config."""
    cfg = shipped(name)
    outcomes = sweep(cfg, SPEEDS_1_TO_8, duration_s=20.0, ideal=True, follow=False)
    vmin = check_vmin(name, outcomes, cfg)
    print(f"\n{name} ({cfg.control.active}), true state: minimum stable speed {vmin} m/s")


@pytest.mark.slow
@pytest.mark.timeout(1800)  # 26 full-cycle runs of 20 s per vehicle (about 1 min on 2 quiet cores)
@pytest.mark.parametrize("name", ["escooter", "bicycle-red"])
def test_min_stable_speed_full_cycle(name: str) -> None:
    """``sweep speed --no-follow`` on the full cycle: 0.05 m/s steps near the boundary, then on to 8 m/s.

    Tolerance: the estimator, the sensors, the 20 ms steering-motor lag and the drive's
    speed loop can only take damping away from the true-state loop, so the full cycle's
    boundary is at or above the true-state sweep's, by at most two 0.05 m/s steps (measured:
    one for the e-scooter, two for the red bike; docs/control.md).
    """
    cfg = shipped(name)
    ideal = min_stable_speed(sweep(cfg, SPEEDS_1_TO_8, duration_s=20.0, ideal=True, follow=False))
    assert ideal is not None
    speeds = [1.0, 1.5] + [round(ideal + STEP * i, 3) for i in range(-2, 4)] + [2.5, 3.5, 5.0, 6.5, 8.0]
    outcomes = sweep(cfg, sorted(set(speeds)), duration_s=20.0, follow=False)
    vmin = min_stable_speed(outcomes)
    print(f"\n{name} ({cfg.control.active}), full cycle: {[(o.speed_m_s, o.stable) for o in outcomes]}, vmin {vmin}")
    assert vmin is not None
    assert ideal - 1e-9 <= vmin <= ideal + 2 * STEP + 1e-9, (vmin, ideal)
    assert all(o.fell for o in outcomes if o.speed_m_s < ideal - STEP - 1e-9)  # below the boundary it falls
    assert all(o.stable and not o.fell for o in outcomes if o.speed_m_s >= vmin)  # up at every speed above, to 8


def test_the_thesis_controller_on_the_scooter() -> None:
    """S1 app. C.1's own controller (cascade P 1.3 / P 3) on the e-scooter: 1.70 m/s, the thesis' 1.7."""
    cfg = with_overrides(shipped("escooter"), controller="cascade", updates=THESIS_CASCADE)
    outcomes = sweep(cfg, SPEEDS_1_TO_8, duration_s=20.0, ideal=True, follow=False)
    vmin = check_vmin("escooter", outcomes, cfg)
    assert 1.7 - 1e-9 <= vmin <= 1.75 + 1e-9


def test_following_the_path_changes_the_boundary() -> None:
    """Following the trajectory, the path tracker feeds back roll, roll rate and steer: the red
    bike stays up at 1.6 m/s, below its balancing loop's boundary (2.0 m/s), where alone it falls."""
    cfg = shipped("bicycle-red")
    (alone,) = sweep(cfg, [1.6], duration_s=10.0, follow=False)
    (following,) = sweep(cfg, [1.6], duration_s=10.0, follow=True)
    assert alone.fell and not alone.stable
    assert following.stable and not following.fell


def sim_json(*args: str) -> dict[str, object]:
    import contextlib
    import io

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["sim", *args, "--json"]) == 0
    data: dict[str, object] = json.loads(out.getvalue())
    return data


@pytest.mark.parametrize("name,follow", [("bicycle-red", True), ("escooter", False)])
def test_sim_agrees_with_sweep_at_speeds_no_test_names(name: str, follow: bool) -> None:
    rng = np.random.default_rng()  # a different speed every time: nothing here is tuned to one
    # up to safety.max_speed_m_s: beyond it sim's supervisor refuses the start (the sweep raises it)
    v = round(float(rng.uniform(2.2, shipped(name).safety.max_speed_m_s)), 2)
    (o,) = sweep(shipped(name), [v], duration_s=10.0, follow=follow)
    args = ["--config", str(CONFIGS / f"{name}.yaml"), "--speed", str(v), "--initial-roll-deg", "2", "--duration", "10"]
    data = sim_json(*args, *([] if follow else ["--no-follow"]))
    print(f"\n{name} at {v} m/s: sweep {o.as_json()}, sim {data}")
    assert data["fell"] is o.fell is False
    assert o.stable
    assert data["max_abs_roll_deg"] == pytest.approx(o.max_abs_angle_deg, abs=1e-3)


def test_hardware_gains_stay_up_60_s_on_the_circle() -> None:
    cfg = with_overrides(
        shipped("escooter"),
        controller="pd",
        trajectory="circle",
        updates={"control.balance.kp": 1.0, "control.balance.kd": 3.0},
    )
    res = run_closed_loop(cfg, duration_s=60.0, speed_m_s=2.5, initial_roll_deg=2.0, seed=0)
    m = res.metrics
    print(f"\nKp 1, Kd 3 at 2.5 m/s on the 5 m circle: {m.as_json()}")
    assert not m.fell and m.duration_s == pytest.approx(60.0)
    assert m.max_abs_roll_deg < 20.0
    assert m.rms_lateral_error_m < 1.0  # it follows the circle, not just stays up


def test_d_sweep_of_appendix_c2() -> None:
    """P = 1.3 at 2.5 m/s, D from 1.0 to 4.5, both readings of the thesis' P and D (true state)."""
    base = shipped("escooter")
    ds = [1.0, 1.2, 1.3, 1.4, 1.5, 1.6, 1.8, 2.0, 3.0, 4.5]
    p = LeanSteerParams.from_config(base)
    report = {}
    for controller, kp_of in (("pd", lambda d: 1.3), ("cascade", lambda d: 1.3 * d)):
        cfg = with_overrides(base, controller=controller, trajectory="ascending_sine", updates=THESIS_CASCADE)
        outcomes = sweep(cfg, [2.5], kp=[1.3], kd=ds, duration_s=20.0, ideal=True, follow=False)
        stable = {o.kd: o.stable for o in outcomes}
        report[controller] = [d for d in ds if stable[d]]
        for d in ds:
            margin = float(np.max(np.linalg.eigvals(leansteer_closed_loop_matrix(2.5, p, kp_of(d), d)).real))
            if abs(margin) > 0.05:  # away from the boundary, the sweep agrees with the linear model
                assert stable[d] == (margin < 0), (controller, d, margin)
        # the thesis: D = 1.2 and 1.3 oscillate, "D > 1.4" needed
        assert not stable[1.2] and not stable[1.3] and not stable[1.4]
        assert stable[2.0] and stable[3.0] and stable[4.5]
    print(f"\nD balancing at P = 1.3, 2.5 m/s: {report}")
