"""The topic registry, generated schemas, and the Foxglove types against Foxglove's own schemas."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import jsonschema
import pytest

from core.config import TasksConfig
from core.messages import GnssFix, LeanSteerEstimate, SupervisorEvent, SupervisorState
from core.runtime import foxglove
from core.runtime.topics import TOPICS, derive, encode, inline_refs, schema_of

REQUIRED_TOPICS = {
    "/imu", "/gnss", "/steering", "/drive", "/wheels", "/estop_input", "/cmd/steering", "/cmd/drive",
    "/cmd/wheels", "/estimate", "/controller", "/supervisor/state", "/supervisor/events", "/loop",
    "/sim/truth", "/tf", "/gnss/fix", "/log",
}


def test_registry_has_every_required_topic_once() -> None:
    names = [t.name for t in TOPICS]
    assert len(names) == len(set(names))
    assert set(names) >= REQUIRED_TOPICS


def test_nominal_rates_follow_the_task_periods() -> None:
    tasks = TasksConfig(imu_period_s=0.002, control_period_s=0.004, gnss_period_s=0.2, telemetry_period_s=0.1)
    by = {t.name: t for t in TOPICS}
    assert by["/imu"].nominal_rate_hz(tasks) == pytest.approx(500)
    assert by["/estimate"].nominal_rate_hz(tasks) == pytest.approx(250)
    assert by["/gnss"].nominal_rate_hz(tasks) == pytest.approx(5)
    assert by["/loop"].nominal_rate_hz(tasks) == pytest.approx(10)
    assert by["/supervisor/events"].nominal_rate_hz(tasks) is None
    assert by["/supervisor/events"].keep == "all"


def _refs(node: Any) -> int:
    if isinstance(node, dict):
        return int("$ref" in node) + sum(_refs(v) for v in node.values())
    if isinstance(node, list):
        return sum(_refs(v) for v in node)
    return 0


def test_every_generated_schema_is_self_contained_and_valid() -> None:
    for t in TOPICS:
        for model in t.models:
            name, data = schema_of(model)
            schema = json.loads(data)
            assert _refs(schema) == 0, name
            jsonschema.Draft202012Validator.check_schema(schema)


def test_inline_refs_rejects_recursion() -> None:
    schema = {"$defs": {"A": {"properties": {"a": {"$ref": "#/$defs/A"}}}}, "$ref": "#/$defs/A"}
    with pytest.raises(ValueError):
        inline_refs(schema)


def _load(shared: Path, name: str) -> dict[str, Any]:
    return json.loads((shared / "foxglove-schemas" / f"{name}.json").read_text())


def _shape(node: Any) -> Any:
    """The structure of a schema without its prose: types, properties, required, enums, bounds."""
    if isinstance(node, dict):
        keep = {k: _shape(v) for k, v in node.items() if k not in ("description", "$comment", "title")}
        return keep
    if isinstance(node, list):
        return [_shape(v) for v in node]
    return node


@pytest.mark.reference
@pytest.mark.parametrize("name", ["FrameTransform", "LocationFix", "Log"])
def test_our_foxglove_schemas_match_foxglove_s(shared_reference: Path, name: str) -> None:
    theirs = _load(shared_reference, name)
    ours = foxglove.SCHEMAS[f"foxglove.{name}"]
    assert ours["title"] == theirs["title"]
    assert _shape(ours) == _shape(theirs)


@pytest.mark.reference
def test_converted_messages_validate_against_foxglove_schemas(shared_reference: Path) -> None:
    est = LeanSteerEstimate(
        t_s=1.25, x_m=3.0, y_m=-2.0, yaw_rad=0.7, roll_rad=0.1, roll_rate_rad_s=0.0, steer_rad=0.0,
        speed_m_s=2.0, covariance_diag=(0.1,) * 7,
    )
    fix = GnssFix(t_s=1.0, fix_type=3, carr_soln=2, num_sv=12, lat_deg=57.7, lon_deg=11.97, h_acc_m=0.02,
                  speed_m_s=2.0, heading_deg=90.0)
    ev = SupervisorEvent(t_s=2.0, previous=SupervisorState.RUNNING, state=SupervisorState.ESTOP,
                         reason="hardware e-stop pressed", source="estop:hardware", stop_category=1)
    epoch = 1_700_000_000_000_000_000
    out = list(derive("/estimate", est, epoch)) + list(derive("/gnss", fix, epoch)) + list(
        derive("/supervisor/events", ev, epoch)
    )
    assert [t for t, _ in out] == ["/tf", "/gnss/fix", "/log"]
    for _, msg in out:
        name = foxglove.SCHEMA_NAME_OF[type(msg)].removeprefix("foxglove.")
        jsonschema.validate(json.loads(encode(msg)), _load(shared_reference, name))
    tf = out[0][1]
    assert isinstance(tf, foxglove.FrameTransform)
    assert tf.timestamp.to_ns() == epoch + 1_250_000_000
    q = tf.rotation
    assert math.isclose(q.x**2 + q.y**2 + q.z**2 + q.w**2, 1.0)
    loc = out[1][1]
    assert isinstance(loc, foxglove.LocationFix)
    assert loc.velocity is not None and loc.velocity.x == pytest.approx(2.0)  # heading 90 deg: east
    assert "ESTOP" in out[2][1].message  # type: ignore[attr-defined]


def test_quaternion_rotates_as_the_frames_say() -> None:
    # yaw 90 deg: body x (forward) points world y (north)
    q = foxglove.quaternion_from_euler(0.0, 0.0, math.pi / 2)
    assert (q.z, q.w) == (pytest.approx(math.sqrt(0.5)), pytest.approx(math.sqrt(0.5)))
    # roll +30 deg is leaning right: the body's z axis tilts toward -y (right)
    q = foxglove.quaternion_from_euler(math.radians(30), 0.0, 0.0)
    # z axis of body in world: R[:,2] = (2(xz+wy), 2(yz-wx), 1-2(x^2+y^2))
    zy = 2 * (q.y * q.z - q.w * q.x)
    assert zy < 0


def test_no_pose_and_no_fix_when_not_finite_or_no_fix() -> None:
    est = LeanSteerEstimate(t_s=0.0, x_m=math.nan, y_m=0.0, yaw_rad=0.0, roll_rad=0.0, roll_rate_rad_s=0.0,
                            steer_rad=0.0, speed_m_s=0.0, covariance_diag=())
    assert list(derive("/estimate", est, 0)) == []
    nofix = GnssFix(t_s=0.0, fix_type=0, carr_soln=0, num_sv=0, lat_deg=0.0, lon_deg=0.0, h_acc_m=99.0,
                    speed_m_s=0.0, heading_deg=0.0)
    assert list(derive("/gnss", nofix, 0)) == []


def test_the_runtime_docs_list_every_topic() -> None:
    doc = (Path(__file__).resolve().parents[3] / "docs" / "runtime.md").read_text()
    missing = [t.name for t in TOPICS if f"`{t.name}`" not in doc]
    assert missing == []
