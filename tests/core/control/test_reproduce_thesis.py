"""S1 (Chalmers 2023 thesis) sec. 4.1 and appendix C reproduced on the models, batch-simulated.

- Minimum stable speed with inner P 3 and outer P 1.3 (app. C.1: the circle; inner and outer
  D and I zero): the e-scooter within 1.5-2.1 m/s (thesis 1.7-1.8), the red bike higher
  (thesis 2.0). Tolerance: the sweep's 0.05 m/s step; the sweep must also agree with the
  linear model's own stability boundary: from one step below to two above (just above the
  boundary the roll decays too slowly for the 20 s run to call it stable).
- Kp = 1, Kd = 3 at 2.5 m/s on the circle: stays up 60 s (device-level simulator,
  estimator in the loop, following the circle).
- App. C.2, the D sweep at P = 1.3 and 2.5 m/s: which D balance, against "D > 1.4".
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from core.closedloop import min_stable_speed, run_closed_loop, sweep, with_overrides
from core.config import ScooterdeckConfig, load_config
from core.models.leansteer import LeanSteerParams, leansteer_closed_loop_matrix

CONFIGS = Path(__file__).parents[3] / "configs"
THESIS_CASCADE = {
    "control.roll_tracking.outer_kp": 1.3,
    "control.roll_tracking.inner_kp": 3.0,
    "control.roll_tracking.inner_kd": 0.0,
}
STEP = 0.05


def cascade_config(name: str) -> ScooterdeckConfig:
    return with_overrides(
        load_config(CONFIGS / f"{name}.yaml"), controller="cascade", trajectory="circle", updates=THESIS_CASCADE
    )


def linear_vmin(cfg: ScooterdeckConfig, kp: float, kd: float) -> float:
    p = LeanSteerParams.from_config(cfg)
    for v in np.arange(0.5, 5.0, 0.001):
        if all(
            np.max(np.linalg.eigvals(leansteer_closed_loop_matrix(u, p, kp, kd)).real) < 0
            for u in (v, v + 0.5, v + 2.0)
        ):
            return float(v)
    raise AssertionError("never stable")


@pytest.fixture(scope="module")
def vmins() -> dict[str, tuple[float | None, float]]:
    out = {}
    for name in ("escooter", "bicycle-red"):
        cfg = cascade_config(name)
        speeds = [round(1.2 + STEP * i, 3) for i in range(28)]  # 1.2 .. 2.55 m/s
        outcomes = sweep(cfg, speeds, duration_s=20.0)
        out[name] = (min_stable_speed(outcomes), linear_vmin(cfg, 1.3 * 3.0, 3.0))
    print(f"\nminimum stable speed (sweep, linear model): {out}")
    return out


def test_scooter_min_stable_speed_in_the_thesis_range(vmins: dict[str, tuple[float | None, float]]) -> None:
    swept, linear = vmins["escooter"]
    assert swept is not None
    assert 1.5 <= swept <= 2.1
    assert linear - STEP - 1e-9 <= swept <= linear + 2 * STEP + 1e-9


def test_red_bike_needs_more_speed(vmins: dict[str, tuple[float | None, float]]) -> None:
    bike, linear = vmins["bicycle-red"]
    scooter, _ = vmins["escooter"]
    assert bike is not None and scooter is not None
    assert bike > scooter
    assert linear - STEP - 1e-9 <= bike <= linear + 2 * STEP + 1e-9


def test_hardware_gains_stay_up_60_s_on_the_circle() -> None:
    cfg = with_overrides(
        load_config(CONFIGS / "escooter.yaml"),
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
    """P = 1.3 at 2.5 m/s, D from 1.0 to 4.5, both readings of the thesis' P and D."""
    base = load_config(CONFIGS / "escooter.yaml")
    ds = [1.0, 1.2, 1.3, 1.4, 1.5, 1.6, 1.8, 2.0, 3.0, 4.5]
    p = LeanSteerParams.from_config(base)
    report = {}
    for controller, kp_of in (("pd", lambda d: 1.3), ("cascade", lambda d: 1.3 * d)):
        cfg = with_overrides(base, controller=controller, trajectory="ascending_sine", updates=THESIS_CASCADE)
        outcomes = sweep(cfg, [2.5], kp=[1.3], kd=ds, duration_s=20.0)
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
