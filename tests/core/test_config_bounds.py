"""Physical bounds and cross-field checks: what the models cannot run is refused, naming why."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import pytest
import yaml

from core.config import ConfigError, console_problems, load_config, parse_config

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def doc(name: str = "escooter.yaml") -> dict[str, Any]:
    data = yaml.safe_load((CONFIGS / name).read_text())
    assert isinstance(data, dict)
    return data


def with_values(data: dict[str, Any], **paths: Any) -> dict[str, Any]:
    out = copy.deepcopy(data)
    for dotted, value in paths.items():
        node = out
        keys = dotted.split("__")
        for k in keys[:-1]:
            node = node.setdefault(k, {})
        node[keys[-1]] = value
    return out


def refusal(data: dict[str, Any]) -> str:
    with pytest.raises(ConfigError) as info:
        parse_config(data)
    return str(info.value)


@pytest.mark.parametrize("field", ["estop_decel_m_s2", "stop_decel_m_s2"])
def test_a_stop_that_never_ends_is_refused(field: str) -> None:
    text = refusal(with_values(doc(), **{f"safety__{field}": 1e-300}))
    assert f"safety.{field}" in text and ">=" in text


def test_an_estop_gentler_than_a_controlled_stop_is_refused() -> None:
    text = refusal(with_values(doc(), safety__estop_decel_m_s2=0.6, safety__stop_decel_m_s2=0.9))
    assert "estop_decel_m_s2" in text and "at least as hard" in text


@pytest.mark.parametrize(
    ("path", "value"),
    [("vehicle__lambda_deg", 1e-300), ("vehicle__m_kg", 1e-300), ("vehicle__inertia_front_kg_m2", 1e-300),
     ("vehicle__lr_m", 1e-300)],
)
def test_degenerate_lean_steer_geometry_is_refused(path: str, value: float) -> None:
    text = refusal(with_values(doc(), **{path: value}))
    assert path.replace("__", ".") in text


@pytest.mark.parametrize("path", ["vehicle__M_B", "vehicle__M_W"])
def test_a_weightless_segway_is_refused(path: str) -> None:
    assert path.replace("__", ".") in refusal(with_values(doc("segway.yaml"), **{path: 1e-300}))


def test_a_slow_control_period_with_long_staleness_is_refused() -> None:
    """The attack's case: 1 s control period, 5 s staleness (the simulated scooter fell in 2 s)."""
    data = with_values(
        doc(), tasks__control_period_s=1.0, tasks__imu_period_s=1.0,
        safety__staleness={"imu_s": 5, "steering_s": 5, "drive_s": 5, "gnss_s": 5},
    )
    text = refusal(data)
    assert "tasks.control_period_s" in text and "too slow to balance" in text
    assert "safety.staleness.imu_s" in text and "fall time" in text


def test_a_staleness_limit_below_two_periods_is_refused() -> None:
    text = refusal(with_values(doc(), safety__staleness={"imu_s": 0.015}))
    assert "safety.staleness.imu_s" in text and "would look stale" in text


@pytest.mark.parametrize("value", ["2.5", True, [2.5]])
def test_a_number_must_be_a_number(value: Any) -> None:
    text = refusal(with_values(doc(), trajectory__reference_speed_m_s=value))
    assert "trajectory.reference_speed_m_s" in text


def test_an_integer_is_still_a_valid_float_and_text_no_integer() -> None:
    assert parse_config(with_values(doc(), trajectory__reference_speed_m_s=2)).trajectory.reference_speed_m_s == 2
    assert "safety.max_loop_overruns" in refusal(with_values(doc(), safety__max_loop_overruns="10"))
    assert "safety.estop_requires_token" in refusal(with_values(doc(), safety__estop_requires_token="true"))
    assert "poles" in refusal(with_values(
        doc("segway.yaml"), control__pole_placement={"poles": [["-0.7", 1], [-0.7, -1], [-8.2, 3], [-8.2, -3]]}))


@pytest.mark.parametrize("name", ["E-scooter\u202e", "bell\x07", "line\nbreak", "zero\u200bwidth"])
def test_control_and_bidi_characters_in_names_are_refused(name: str) -> None:
    text = refusal(with_values(doc(), name=name))
    assert "name" in text and "U+" in text


def test_a_plain_unicode_name_is_fine() -> None:
    assert parse_config(with_values(doc(), name="Sparkcykel – Göteborg 2 m/s")).name.startswith("Spark")


def test_the_benchmark_bicycle_is_analysis_only() -> None:
    bench = load_config(CONFIGS / "benchmark-bicycle.yaml")
    assert any("analysis only" in p for p in console_problems(bench))
    for name in ("escooter.yaml", "segway.yaml", "bicycle-red.yaml"):
        assert console_problems(load_config(CONFIGS / name)) == []
