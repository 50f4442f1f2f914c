"""The typed configuration: shipped configs validate, bad input is rejected naming the field."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from core.config import (
    ConfigError,
    ScooterdeckConfig,
    config_schema,
    config_to_data,
    diff_documents,
    dump_yaml,
    live_tunable_paths,
    load_config,
    load_yaml_text,
    non_live_changes,
    parse_config,
)

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
SHIPPED = sorted(CONFIGS.glob("*.yaml"))


def escooter_doc() -> dict[str, Any]:
    data = yaml.safe_load((CONFIGS / "escooter.yaml").read_text())
    assert isinstance(data, dict)
    return data


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_every_shipped_config_validates(path: Path) -> None:
    config = load_config(path)
    assert isinstance(config, ScooterdeckConfig)
    # Round trip: dump and parse again gives an equal model.
    assert parse_config(load_yaml_text(dump_yaml(config))) == config


def test_the_four_vehicles_are_shipped() -> None:
    kinds = {load_config(p).vehicle.kind for p in SHIPPED}
    assert {"escooter", "bicycle", "segway", "benchmark-bicycle"} <= kinds


def test_escooter_values_are_the_thesis_values() -> None:
    c = load_config(CONFIGS / "escooter.yaml")
    v = c.vehicle
    assert v.kind == "escooter"
    assert (v.inertia_front_kg_m2, v.r_wheel_m, v.h_m, v.lr_m, v.c_m, v.m_kg, v.lambda_deg) == (
        0.039, 0.1079, 0.23, 0.4401, 0.03, 18.2, 78.7,
    )
    assert math.isclose(v.wheelbase_m, 0.88, abs_tol=1e-12)
    assert c.motors.steering is not None
    assert c.motors.steering.rad_per_count == pytest.approx(2 * math.pi / 1400)


def test_config_is_frozen() -> None:
    c = load_config(CONFIGS / "escooter.yaml")
    with pytest.raises(ValidationError):
        c.name = "changed"  # type: ignore[misc]


def _problems(doc: dict[str, Any]) -> list[str]:
    with pytest.raises(ConfigError) as info:
        parse_config(doc)
    return [p.path for p in info.value.problems]


def _set(doc: dict[str, Any], path: str, value: Any) -> dict[str, Any]:
    d = copy.deepcopy(doc)
    node = d
    keys = path.split(".")
    for k in keys[:-1]:
        node = node[k]
    node[keys[-1]] = value
    return d


@pytest.mark.parametrize(
    ("path", "value", "expect"),
    [
        ("vehicle.h_m", -0.2, "vehicle.h_m"),
        ("vehicle.h_m", float("nan"), "vehicle.h_m"),
        ("vehicle.m_kg", float("inf"), "vehicle.m_kg"),
        ("vehicle.m_kg", "heavy", "vehicle.m_kg"),
        ("tasks.control_period_s", -0.01, "tasks.control_period_s"),
        ("safety.heartbeat_timeout_s", 0.01, "safety.heartbeat_timeout_s"),
        ("safety.heartbeat_timeout_s", 6.0, "safety.heartbeat_timeout_s"),
        ("drivers.imu", {"kind": "teleporter"}, "drivers.imu"),
        ("drivers.drive", {"kind": "vesc"}, "drivers.drive.port"),
        ("control.active", "lqg", "control.active"),
        ("trajectory.shape", {"kind": "table", "points": [[0, 0]]}, "trajectory.shape.points"),
        ("trajectory.shape", {"kind": "table", "points": [[0, 0], [1, 1], [1, 1]]}, "trajectory.shape.points"),
        ("trajectory.shape", {"kind": "circle", "radius_m": 0}, "trajectory.shape.radius_m"),
    ],
)
def test_bad_values_are_rejected_naming_the_field(path: str, value: Any, expect: str) -> None:
    assert expect in _problems(_set(escooter_doc(), path, value))


def test_unknown_field_is_rejected() -> None:
    doc = escooter_doc()
    doc["vehicle"]["wings"] = 2
    assert "vehicle.wings" in _problems(doc)
    doc = escooter_doc()
    doc["colour"] = "red"
    assert "colour" in _problems(doc)


def test_problem_text_gives_value_unit_and_range() -> None:
    with pytest.raises(ConfigError) as info:
        parse_config(_set(escooter_doc(), "vehicle.h_m", -0.2))
    (problem,) = info.value.problems
    text = problem.text()
    assert problem.unit == "m"
    assert "-0.2" in text and "unit m" in text and "<= 3.0" in text


def test_vehicle_and_controller_must_agree() -> None:
    assert "" in _problems(_set(escooter_doc(), "control.active", "backstepping"))


def test_duplicate_yaml_keys_are_rejected() -> None:
    with pytest.raises(ConfigError, match="duplicate key"):
        load_yaml_text("name: a\nname: b\n")


def test_schema_has_unit_and_range_on_every_numeric_field() -> None:
    schema = config_schema()
    missing: list[str] = []

    def walk(node: Any, where: str) -> None:
        if isinstance(node, dict):
            kinds = node.get("type")
            if "properties" in node:
                for name, prop in node["properties"].items():
                    walk(prop, f"{where}.{name}")
            numeric = kinds in ("number", "integer") or any(
                isinstance(a, dict) and a.get("type") in ("number", "integer") for a in node.get("anyOf", [])
            )
            if numeric and "enum" not in node and "const" not in node and "unit" not in node:
                missing.append(where)
            # Tuple items carry their unit on the tuple field itself, so items are not walked.
            for key in ("$defs", "anyOf", "oneOf"):
                if key == "anyOf" and "unit" in node:
                    continue  # an optional number: the unit sits on the field, beside anyOf
                sub = node.get(key)
                if isinstance(sub, dict):
                    for k, v in sub.items():
                        walk(v, f"{where}/{k}")
                elif isinstance(sub, list):
                    for i, v in enumerate(sub):
                        walk(v, f"{where}[{i}]")
        elif isinstance(node, list):
            for v in node:
                walk(v, where)

    walk(schema, "")
    assert missing == []
    json.dumps(schema)


def test_live_tunable_fields_are_controller_values() -> None:
    paths = live_tunable_paths()
    assert "control.balance.kp" in paths and "control.backstepping.k1" in paths
    assert not any(p.startswith(("vehicle", "drivers", "safety")) for p in paths)


def test_non_live_changes() -> None:
    a = parse_config(escooter_doc())
    b = parse_config(_set(escooter_doc(), "control.balance.kp", 2.0))
    c = parse_config(_set(escooter_doc(), "vehicle.m_kg", 20.0))
    assert non_live_changes(a, b) == []
    assert non_live_changes(a, c) == ["vehicle.m_kg"]


def test_diff_documents_names_changed_fields() -> None:
    a = escooter_doc()
    b = _set(a, "vehicle.h_m", 0.3)
    changes = diff_documents(config_to_data(parse_config(a)), config_to_data(parse_config(b)))
    assert [(c.path, c.a, c.b) for c in changes] == [("vehicle.h_m", 0.23, 0.3)]


# (below h = 0.025 m the vehicle falls faster than the 10 ms control period can follow: refused)
@settings(max_examples=40, deadline=None)
@given(h=st.floats(min_value=0.03, max_value=3.0), kp=st.floats(min_value=0, max_value=100))
def test_valid_documents_survive_dump_and_load(h: float, kp: float) -> None:
    doc = _set(_set(escooter_doc(), "vehicle.h_m", h), "control.balance.kp", kp)
    config = parse_config(doc)
    assert parse_config(load_yaml_text(dump_yaml(config))) == config
