"""core.messages.trusted: the messages the cycle builds without validation equal the validated ones."""

from __future__ import annotations

import pytest

from core.messages import (
    ControllerInternals,
    DriveCommand,
    LeanSteerEstimate,
    SegwayEstimate,
    SteeringCommand,
    SupervisorState,
    SupervisorStatus,
    WheelsCommand,
    released_commands,
    trusted,
)

CASES = [
    (SteeringCommand, {"t_s": 1.5, "steer_rate_rad_s": -0.25, "enabled": True}),
    (DriveCommand, {"t_s": 1.5, "mode": "current", "value": 3.0}),
    (DriveCommand, {"t_s": 1.5, "mode": "release"}),
    (WheelsCommand, {"t_s": 0.0, "left_torque_nm": 1.0, "right_torque_nm": -1.0}),
    (ControllerInternals, {"t_s": 2.0, "controller": "pd", "torque_nm": 2.0, "steer_limit_hit": True}),
    (ControllerInternals, {"steer_limit_hit": False, "t_s": 2.0, "controller": "path", "roll_ref_rad": 0.1}),
    (LeanSteerEstimate, {"t_s": 0.01, "x_m": 1.0, "y_m": -2.0, "yaw_rad": 0.3, "roll_rad": 0.01,
                         "roll_rate_rad_s": 0.0, "steer_rad": 0.02, "speed_m_s": 2.5,
                         "covariance_diag": (0.001, 0.002, 0.1, 1e-5, 0.05, 1e-3, 0.5)}),
    (SegwayEstimate, {"t_s": 0.005, "pitch_rad": 0.1, "pitch_rate_rad_s": -0.2, "gyro_bias_rad_s": 0.001,
                      "position_m": 3.0, "speed_m_s": 0.5, "yaw_rad": 0.0, "x_m": 3.0, "y_m": 0.0,
                      "covariance_diag": (0.01, 0.02, 0.0004)}),
    (SupervisorStatus, {"t_s": 1.0, "state": SupervisorState.STOPPING, "reason": "stop", "awaiting_catch": True}),
]


@pytest.mark.parametrize(("cls", "values"), CASES)
def test_trusted_equals_and_serializes_as_the_validated_message(cls: type, values: dict) -> None:
    checked, fast = cls(**values), trusted(cls, **values)
    assert type(fast) is cls
    assert fast == checked
    assert fast.model_dump_json() == checked.model_dump_json()
    assert fast.model_dump() == checked.model_dump()
    assert fast.model_fields_set == checked.model_fields_set
    assert fast.model_copy(update={"t_s": 9.0}) == checked.model_copy(update={"t_s": 9.0})
    with pytest.raises(Exception, match="frozen"):
        fast.t_s = 3.0


def test_trusted_refuses_unknown_and_missing_fields() -> None:
    with pytest.raises(TypeError, match="unknown fields \\['speed'\\]"):
        trusted(SteeringCommand, t_s=0.0, steer_rate_rad_s=0.0, enabled=True, speed=1.0)
    with pytest.raises(TypeError, match="missing fields \\['enabled'\\]"):
        trusted(SteeringCommand, t_s=0.0, steer_rate_rad_s=0.0)


def test_released_commands_release_every_actuator() -> None:
    steer, drive, wheels = released_commands(4.0)
    assert steer == SteeringCommand(t_s=4.0, steer_rate_rad_s=0.0, enabled=False)
    assert drive == DriveCommand(t_s=4.0, mode="release", value=0.0)
    assert wheels == WheelsCommand(t_s=4.0, left_torque_nm=0.0, right_torque_nm=0.0, released=True)


def test_trusted_with_every_field_in_order_or_not_is_the_validated_message() -> None:
    """All fields given in declaration order take the fast path (the kwargs dict is the field
    dict); another order or a partial set takes the template: the same model and bytes."""
    from core.messages import SteeringCommand, trusted

    values = {"t_s": 0.5, "steer_rate_rad_s": -0.25, "enabled": True}
    validated = SteeringCommand(**values)
    in_order = trusted(SteeringCommand, **values)
    shuffled = trusted(SteeringCommand, enabled=True, steer_rate_rad_s=-0.25, t_s=0.5)
    for m in (in_order, shuffled):
        assert m == validated
        assert m.model_dump_json() == validated.model_dump_json()
        assert list(m.__dict__) == list(validated.__dict__)
        assert m.model_fields_set == validated.model_fields_set
    values["t_s"] = 9.0  # the caller's dict is not the message's
    assert in_order.t_s == 0.5
