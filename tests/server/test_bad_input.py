"""Bad input on every route: missing, extra, wrongly typed and out-of-range fields, broken bodies,
huge bodies, bad query and path parameters. Always a 4xx naming the field, never a 5xx, and
nothing changes."""

from __future__ import annotations

from typing import Any

import pytest
from server_testkit import Served

BIG = 2**60
# Fields that may be null (absent means the default).
NULLABLE = {"client_name", "speed_m_s", "trajectory"}


def wrong_types(example: Any) -> list[Any]:
    """JSON values of every other type than the example's (strict: no "1" for 1, no true for 1)."""
    if isinstance(example, bool):
        return ["true", 1, None, [], {}]
    if isinstance(example, int):
        return ["1", 1.5, True, None, [], {}]
    if isinstance(example, float):
        return ["1.0", True, None, [], {}]
    return [1, 1.5, True, None, [], {}]

# route -> a valid body template ("LEASE" is replaced by the lease) and its fields' bad values
ROUTES: dict[tuple[str, str], dict[str, Any]] = {
    ("POST", "/api/control/acquire"): {
        "body": {"client_name": "panel", "take_over": False},
        "required": [],
        "bad": {"client_name": ["", "x" * 65, "tab\there", 5], "take_over": ["yes", 1, None]},
    },
    ("POST", "/api/control/release"): {
        "body": {"lease": "LEASE"},
        "required": ["lease"],
        "bad": {"lease": ["short", "x" * 129, 12345678901, None]},
    },
    ("POST", "/api/control/heartbeat"): {
        "body": {"lease": "LEASE"},
        "required": ["lease"],
        "bad": {"lease": ["", "x" * 129, [], None]},
    },
    ("POST", "/api/run/start"): {
        "body": {"lease": "LEASE", "speed_m_s": 1.0, "trajectory": "circle"},
        "required": ["lease"],
        "bad": {"speed_m_s": [16, -16, "1", True], "trajectory": ["", "x" * 65, 3]},
    },
    ("POST", "/api/run/stop"): {
        "body": {"reason": "done"},
        "required": [],
        "bad": {"reason": ["", "x" * 201, 7, None]},
    },
    ("POST", "/api/drive"): {
        "body": {"lease": "LEASE", "seq": 1, "t_s": 1.0, "speed_m_s": 1.0, "turn": 0.0,
                 "follow_trajectory": False},
        "required": ["lease", "seq", "t_s"],
        "bad": {"seq": [-1, BIG, 1.5, "2"], "t_s": [-1.0, 1e13, "now"], "speed_m_s": [15.5, -15.5, "fast"],
                "turn": [1.01, -2, "left"], "follow_trajectory": [1, "true"]},
    },
    ("POST", "/api/config/rollback"): {
        "body": {"version": 1},
        "required": ["version"],
        "bad": {"version": [0, -1, 10**10, 1.5, "1"]},
    },
    ("POST", "/api/calibration/gyro"): {
        "body": {"duration_s": 2.0},
        "required": ["duration_s"],
        "bad": {"duration_s": [0.1, 0, -1, 121, "2", None]},
    },
    ("PUT", "/api/calibration/accel"): {
        "body": {"offset_x_m_s2": 0.1, "offset_y_m_s2": 0.0, "offset_z_m_s2": -0.1},
        "required": ["offset_x_m_s2", "offset_y_m_s2", "offset_z_m_s2"],
        "bad": {"offset_x_m_s2": [5.1, -6, "0"], "offset_y_m_s2": [100, None], "offset_z_m_s2": [[], {}]},
    },
}


def snapshot(served: Served) -> tuple[Any, ...]:
    rt = served.runtime
    control = served.client.get("/api/control", headers=served.op()).json()
    return (rt.state, rt.reason, rt.operator, len(rt.drives), len(rt.applied), len(rt.estops),
            len(served.store.versions()), rt.calibration.state, control["holder"], rt.heartbeats)


def fill(body: dict[str, Any], lease: str) -> dict[str, Any]:
    return {k: (lease if v == "LEASE" else v) for k, v in body.items()}


def cases() -> list[tuple[str, str, str, dict[str, Any] | None, str]]:
    out: list[tuple[str, str, str, dict[str, Any] | None, str]] = []
    for (method, path), spec in ROUTES.items():
        for name in spec["required"]:
            body = {k: v for k, v in spec["body"].items() if k != name}
            out.append((method, path, f"missing-{name}", body, name))
        out.append((method, path, "extra", {**spec["body"], "surprise": 1}, "surprise"))
        for name, example in spec["body"].items():
            for j, value in enumerate(wrong_types(example)):
                if value is None and name in NULLABLE:
                    continue
                out.append((method, path, f"type-{name}-{j}", {**spec["body"], name: value}, name))
        for name, values in spec["bad"].items():
            for j, value in enumerate(values):
                out.append((method, path, f"range-{name}-{j}", {**spec["body"], name: value}, name))
    return out


@pytest.mark.parametrize(("method", "path", "case", "body", "field"),
                         [pytest.param(*c, id=f"{c[0]} {c[1]} {c[2]}") for c in cases()])
def test_bad_field_is_422_naming_it_and_changes_nothing(
    served: Served, method: str, path: str, case: str, body: dict[str, Any], field: str
) -> None:
    lease = served.acquire("holder")
    before = snapshot(served)
    r = served.client.request(method, path, json=fill(body, lease), headers=served.op())
    assert r.status_code == 422, (case, r.status_code, r.text)
    detail = r.json()["detail"]
    assert isinstance(detail, list) and detail
    assert any(field in [str(p) for p in d["loc"]] for d in detail), detail
    assert snapshot(served) == before


@pytest.mark.parametrize(("method", "path"), sorted(ROUTES))
@pytest.mark.parametrize(
    ("content", "ctype"),
    [(b"{not json", "application/json"), (b"[1, 2]", "application/json"), (b'"text"', "application/json"),
     (b"\xff\xfe\x00garbage", "application/octet-stream"), (b'{"lease": NaN}', "application/json"),
     (b"", "application/json")],
    ids=["broken", "array", "string", "binary", "nan", "empty"],
)
def test_broken_bodies_are_4xx_and_change_nothing(
    served: Served, method: str, path: str, content: bytes, ctype: str
) -> None:
    served.acquire("holder")
    before = snapshot(served)
    r = served.client.request(method, path, content=content, headers={**served.op(), "Content-Type": ctype})
    if path in ("/api/control/acquire", "/api/run/stop") and content == b"":
        assert r.status_code in (200, 409), r.text  # every field is optional: an empty body is a request
        return
    assert 400 <= r.status_code < 500, r.text
    assert "detail" in r.json()
    assert snapshot(served) == before


@pytest.mark.parametrize(("method", "path"), [*sorted(ROUTES), ("PUT", "/api/config")])
def test_huge_bodies_are_413(served: Served, method: str, path: str) -> None:
    limit = served.settings.max_body_bytes
    before = snapshot(served)
    r = served.client.request(method, path, content=b"{" + b" " * (limit + 10) + b"}",
                              headers={**served.op(), "Content-Type": "application/json"})
    assert r.status_code == 413 and "over" in r.json()["detail"]
    # a lying, streamed body (no Content-Length) is cut off as well
    def chunks() -> Any:
        for _ in range(limit // 65536 + 2):
            yield b" " * 65536

    headers = {**served.op(), "Content-Type": "application/json"}
    r = served.client.request(method, path, content=chunks(), headers=headers)
    assert r.status_code == 413
    assert snapshot(served) == before


def test_bad_content_length_is_400(served: Served) -> None:
    r = served.client.post("/api/run/stop", content=b"{}", headers={**served.op(), "Content-Length": "lots"})
    assert r.status_code == 400


def test_huge_estop_body_still_stops(served: Served) -> None:
    r = served.client.post("/api/estop", content=b"x" * (served.settings.max_body_bytes * 2))
    assert r.status_code == 200 and r.json()["note"]
    assert served.runtime.state.value == "ESTOP"


@pytest.mark.parametrize(
    "body",
    [b"{broken", b"[]", b'{"reason": 5}', b'{"reason": "x", "extra": 1}', b"reason=form+post", b"\x00\xff"],
)
def test_estop_with_a_bad_body_still_stops(served: Served, body: bytes) -> None:
    """A stop request is never refused for its form: a bad body stops with the default reason."""
    r = served.client.post("/api/estop", content=body)
    assert r.status_code == 200
    assert served.runtime.estops[-1][0] in ("remote e-stop", "x")
    assert served.runtime.state.value == "ESTOP"


def test_estop_reason_is_cleaned(served: Served) -> None:
    served.client.post("/api/estop", json={"reason": "\x1b[31mred\nline" + "y" * 500})
    reason = served.runtime.estops[-1][0]
    assert "\x1b" not in reason and "\n" not in reason and len(reason) <= 200


@pytest.mark.parametrize(
    "url",
    ["/api/events?limit=0", "/api/events?limit=1001", "/api/events?limit=ten", "/api/config/diff?a=1",
     "/api/config/diff?a=0&b=1", "/api/config/diff?a=x&b=1", "/api/config/versions/0",
     "/api/config/versions/-3", "/api/config/versions/abc", "/api/config/versions/99999999999"],
)
def test_bad_query_and_path_parameters_are_422(served: Served, url: str) -> None:
    r = served.client.get(url, headers=served.viewer())
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["loc"][0] in ("query", "path")


def test_unknown_version_is_404(served: Served) -> None:
    assert served.client.get("/api/config/versions/42", headers=served.viewer()).status_code == 404
    assert served.client.get("/api/config/diff?a=1&b=42", headers=served.viewer()).status_code == 404
    r = served.client.post("/api/config/rollback", json={"version": 42}, headers=served.op())
    assert r.status_code == 404 and "42" in r.json()["detail"]


def test_unknown_routes_and_methods_are_4xx(served: Served) -> None:
    assert served.client.get("/api/nothing", headers=served.op()).status_code == 404
    assert served.client.delete("/api/status", headers=served.op()).status_code == 405
