"""Tokens and roles: 401 without or with a wrong token, 403 for too small a role, the login URL."""

from __future__ import annotations

import io
import json
import logging
import os
import stat
from pathlib import Path

import pytest
from server_testkit import OPERATOR, VIEWER, Served, make_served

from core.config import ScooterdeckConfig
from server.auth import OPERATOR_ENV, VIEWER_ENV, RedactTokens, TokenSet, install_log_redaction, load_tokens
from server.settings import COOKIE_NAME

# Every /api route by the least role it needs. A route missing here fails test_every_route_is_classified.
PUBLIC = {("GET", "/api/health"), ("POST", "/api/auth/logout"), ("POST", "/api/estop")}
VIEWER_ROUTES = {
    ("GET", "/api/auth/whoami"),
    ("GET", "/api/status"),
    ("GET", "/api/events"),
    ("GET", "/api/control"),
    ("GET", "/api/config"),
    ("GET", "/api/config/schema"),
    ("GET", "/api/config/versions"),
    ("GET", "/api/config/versions/{n}"),
    ("GET", "/api/config/diff"),
    ("GET", "/api/calibration/gyro"),
    ("GET", "/api/logs"),
    ("GET", "/api/logs/{name}"),
    ("GET", "/api/logs/{name}/csv"),
    ("GET", "/api/run/checks"),
    ("GET", "/api/trajectory/reference"),
    # (logs) trajectory files and past runs
    ("GET", "/api/trajectories"),
    ("GET", "/api/trajectories/{tid}"),
    ("GET", "/api/runs"),
    ("GET", "/api/runs/{name}/player"),
    ("GET", "/api/runs/{name}/series"),
    ("GET", "/api/runs/{name}/frame"),
    ("GET", "/api/runs/{name}/track"),
    # (logsweb) the player's vehicle in the 3D view, the upload limit
    ("GET", "/api/scene/playback"),
    ("PUT", "/api/scene/playback"),
    ("DELETE", "/api/scene/playback"),
    ("GET", "/api/uploads/limit"),
}
NEEDS_A_RUN = {("GET", f"/api/runs/{{name}}/{p}") for p in ("player", "series", "frame", "track")} | {
    ("GET", "/api/trajectories/{tid}"),
    ("PUT", "/api/scene/playback"),  # a pose, and a 3D view to show it in
}
OPERATOR_ROUTES = {
    ("POST", "/api/control/acquire"),
    ("POST", "/api/control/release"),
    ("POST", "/api/control/heartbeat"),
    ("POST", "/api/run/start"),
    ("POST", "/api/run/stop"),
    ("POST", "/api/estop/reset"),
    ("POST", "/api/sim/stand-up"),
    ("POST", "/api/run/catch"),
    ("POST", "/api/drive"),
    ("PUT", "/api/config"),
    ("POST", "/api/config/rollback"),
    ("POST", "/api/calibration/gyro"),
    ("POST", "/api/calibration/gyro/accept"),
    ("PUT", "/api/calibration/accel"),
    ("DELETE", "/api/logs/{name}"),
    # (logs) LabVIEW import, trajectory files, run import and replay
    ("POST", "/api/config/import-labview"),
    ("POST", "/api/config/import-labview/{import_id}/save"),
    ("POST", "/api/trajectories"),
    ("POST", "/api/trajectories/{tid}/select"),
    ("POST", "/api/runs/import"),
    ("POST", "/api/runs/{name}/replay"),
}
SAMPLE_PATH = {"{n}": "1", "{name}": "run-001", "{tid}": "0123456789abcdef", "{import_id}": "0123456789abcdef"}


def concrete(path: str) -> str:
    for k, v in SAMPLE_PATH.items():
        path = path.replace(k, v)
    return path + ("?a=1&b=1" if path.endswith("/diff") else "")


def api_routes(served: Served) -> set[tuple[str, str]]:
    """Every /api route of the OpenAPI document, as (method, path template)."""
    doc = served.client.get("/openapi.json").json()
    return {(m.upper(), p) for p, ops in doc["paths"].items() for m in ops if p.startswith("/api/")}


def test_every_route_is_classified(served: Served) -> None:
    assert api_routes(served) == PUBLIC | VIEWER_ROUTES | OPERATOR_ROUTES


@pytest.mark.parametrize(("method", "path"), sorted(VIEWER_ROUTES | OPERATOR_ROUTES))
def test_no_token_is_401_and_changes_nothing(served: Served, method: str, path: str) -> None:
    before = (served.runtime.state, len(served.store.versions()), served.runtime.operator)
    r = served.client.request(method, concrete(path), json={})
    assert r.status_code == 401, r.text
    assert r.headers["www-authenticate"] == "Bearer"
    assert "missing token" in r.json()["detail"]
    assert (served.runtime.state, len(served.store.versions()), served.runtime.operator) == before


@pytest.mark.parametrize(("method", "path"), sorted(VIEWER_ROUTES | OPERATOR_ROUTES))
@pytest.mark.parametrize(
    "headers",
    [
        {"Authorization": "Bearer wrong-token-wrong-token"},
        {"Authorization": f"Bearer {OPERATOR}x"},
        {"Authorization": f"Basic {OPERATOR}"},
        {"Authorization": "Bearer "},
        {"Cookie": f"{COOKIE_NAME}=nope"},
    ],
    ids=["wrong", "operator+x", "basic-scheme", "empty", "bad-cookie"],
)
def test_wrong_token_is_401(served: Served, method: str, path: str, headers: dict[str, str]) -> None:
    r = served.client.request(method, concrete(path), json={}, headers=headers)
    assert r.status_code == 401, r.text
    assert r.json()["detail"] == "invalid token"


@pytest.mark.parametrize(("method", "path"), sorted(OPERATOR_ROUTES))
def test_viewer_on_operator_route_is_403_and_changes_nothing(served: Served, method: str, path: str) -> None:
    lease = served.acquire("holder")
    before = (served.runtime.state, len(served.store.versions()), served.runtime.operator)
    body = {"lease": lease, "client_name": "viewer", "take_over": True, "seq": 1, "t_s": 1.0, "version": 1,
            "duration_s": 1.0, "offset_x_m_s2": 0, "offset_y_m_s2": 0, "offset_z_m_s2": 0}
    r = served.client.request(method, concrete(path), json=body, headers=served.viewer())
    assert r.status_code == 403, r.text
    assert "operator role" in r.json()["detail"]
    assert (served.runtime.state, len(served.store.versions()), served.runtime.operator) == before


@pytest.mark.parametrize(("method", "path"), sorted(VIEWER_ROUTES - {("GET", "/api/logs/{name}"),
                                                                      ("GET", "/api/logs/{name}/csv")} - NEEDS_A_RUN))
def test_viewer_reads(served: Served, method: str, path: str) -> None:
    r = served.client.request(method, concrete(path), headers=served.viewer())
    assert r.status_code == 200, r.text


def test_whoami_names_the_role(served: Served) -> None:
    assert served.client.get("/api/auth/whoami", headers=served.viewer()).json()["role"] == "viewer"
    assert served.client.get("/api/auth/whoami", headers=served.op()).json()["role"] == "operator"


def test_health_needs_no_token(served: Served) -> None:
    r = served.client.get("/api/health")
    assert r.status_code == 200 and r.json()["status"] == "ok"


# --------------------------------------------------------------------------- login URL and cookie


def test_login_url_sets_a_strict_httponly_cookie_and_redirects(served: Served) -> None:
    r = served.client.get(f"/?token={OPERATOR}&tab=drive", follow_redirects=False)
    assert r.status_code == 303
    assert r.headers["location"] == "/?tab=drive"  # the token leaves the address bar
    cookie = r.headers["set-cookie"]
    assert cookie.startswith(f"{COOKIE_NAME}=") and OPERATOR not in cookie  # a session id, not the token
    assert "HttpOnly" in cookie and "SameSite=Strict" in cookie and "Path=/" in cookie
    # the cookie (kept by the client) now authenticates REST calls (as operator)
    assert served.client.get("/api/auth/whoami").json()["role"] == "operator"


def test_the_raw_token_is_not_a_cookie(served: Served) -> None:
    served.client.cookies.set(COOKIE_NAME, OPERATOR)
    assert served.client.get("/api/auth/whoami").status_code == 401


def test_login_with_a_wrong_token_sets_no_cookie(served: Served) -> None:
    r = served.client.get("/?token=guess", follow_redirects=False)
    assert r.status_code == 401
    assert "set-cookie" not in r.headers


def test_login_with_the_viewer_token_gives_a_viewer(served: Served) -> None:
    served.login(VIEWER)
    assert served.client.get("/api/auth/whoami").json()["role"] == "viewer"
    assert served.client.post("/api/run/stop", json={}).status_code == 403


def test_tokens_in_api_urls_are_not_logins(served: Served) -> None:
    r = served.client.get(f"/api/status?token={OPERATOR}")
    assert r.status_code == 401  # a token in an API URL authenticates nothing


def test_cookie_from_another_origin_cannot_command(served: Served) -> None:
    served.login()
    evil = {"Origin": "http://127.0.0.1:9999"}
    r = served.client.post("/api/control/acquire", json={"client_name": "x"}, headers=evil)
    assert r.status_code == 403 and "cross-origin" in r.json()["detail"]
    assert served.runtime.operator is None
    same = {"Origin": "http://127.0.0.1:8000"}
    assert served.client.post("/api/control/acquire", json={"client_name": "x"}, headers=same).status_code == 200


def test_logout_expires_the_cookie(served: Served) -> None:
    r = served.client.post("/api/auth/logout")
    assert r.status_code == 200
    assert "Max-Age=0" in r.headers["set-cookie"]


# --------------------------------------------------------------------------- e-stop needs no token


def test_estop_needs_no_token(served: Served) -> None:
    r = served.client.post("/api/estop", json={"reason": "pedestrian"})
    assert r.status_code == 200
    assert served.runtime.estops[-1][0] == "pedestrian"
    assert served.runtime.state.value == "ESTOP"


def test_estop_requires_token_when_configured(tmp_path: Path, escooter: ScooterdeckConfig) -> None:
    cfg = escooter.model_copy(update={"safety": escooter.safety.model_copy(update={"estop_requires_token": True})})
    client, runtime, _, _ = make_served(tmp_path, cfg)
    with client:
        assert client.post("/api/estop", json={}).status_code == 401
        r = client.post("/api/estop", json={}, headers={"Authorization": "Bearer nope-nope-nope"})
        assert r.status_code == 401
        assert runtime.estops == []
        # any valid token, viewer included, may stop
        assert client.post("/api/estop", json={}, headers={"Authorization": f"Bearer {VIEWER}"}).status_code == 200
        assert runtime.state.value == "ESTOP"


# --------------------------------------------------------------------------- token file


def test_tokens_are_generated_once_with_mode_0600(tmp_path: Path) -> None:
    path = tmp_path / "data" / "tokens.json"
    tokens, source, warnings = load_tokens(path, env={})
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert len(tokens.operator) >= 40 and tokens.operator != tokens.viewer
    assert "generated" in source.operator and warnings == []
    again, source2, _ = load_tokens(path, env={})
    assert again == tokens and not source2.operator.endswith("(generated)")
    assert json.loads(path.read_text()) == {"operator": tokens.operator, "viewer": tokens.viewer}


def test_environment_tokens_win_and_are_not_written(tmp_path: Path) -> None:
    path = tmp_path / "tokens.json"
    env = {OPERATOR_ENV: "o" * 32, VIEWER_ENV: "v" * 32}
    tokens, source, _ = load_tokens(path, env=env)
    assert (tokens.operator, tokens.viewer) == ("o" * 32, "v" * 32)
    assert source.operator == f"${OPERATOR_ENV}"
    assert not path.exists()


def test_short_env_token_warns_and_equal_tokens_refused(tmp_path: Path) -> None:
    _, _, warnings = load_tokens(tmp_path / "t.json", env={OPERATOR_ENV: "short"})
    assert any("shorter" in w for w in warnings)
    with pytest.raises(RuntimeError, match="must differ"):
        load_tokens(tmp_path / "u.json", env={OPERATOR_ENV: "x" * 20, VIEWER_ENV: "x" * 20})


def test_token_file_readable_by_others_is_fixed(tmp_path: Path) -> None:
    path = tmp_path / "tokens.json"
    load_tokens(path, env={})
    os.chmod(path, 0o644)
    _, _, warnings = load_tokens(path, env={})
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert any("readable by others" in w for w in warnings)


def test_identify_compares_both_and_never_shows_tokens() -> None:
    tokens = TokenSet("a" * 20, "b" * 20)
    assert tokens.identify("a" * 20) == "operator"
    assert tokens.identify("b" * 20) == "viewer"
    assert tokens.identify("a" * 19) is None
    assert tokens.identify(None) is None
    assert tokens.identify("a" * 10_000) is None
    assert "a" * 20 not in repr(tokens)


def test_request_lines_are_redacted_in_logs(served: Served) -> None:
    install_log_redaction()
    stream = io.StringIO()
    handler = logging.StreamHandler(stream)
    logger = logging.getLogger("uvicorn.access")
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    try:
        logger.info('%s - "%s %s HTTP/%s" %d', "127.0.0.1", "GET", f"/?token={OPERATOR}&x=1", "1.1", 303)
        logger.info(f"plain message with token={VIEWER}")
    finally:
        logger.removeHandler(handler)
    text = stream.getvalue()
    assert OPERATOR not in text and VIEWER not in text
    assert "token=***&x=1" in text
    assert any(isinstance(f, RedactTokens) for f in logger.filters)


def test_a_generated_token_never_reads_as_an_option(monkeypatch: pytest.MonkeyPatch) -> None:
    """A token that begins with '-' is taken for an option by a command line (`--token -x...`:
    the examples' argparse refuses it); one in 64 random URL-safe tokens did."""
    import secrets

    import server.auth as auth

    draws = iter(["-leading-dash-token", "_fine-token"])
    monkeypatch.setattr(secrets, "token_urlsafe", lambda n: next(draws))
    assert auth._new_token() == "_fine-token"
    monkeypatch.undo()
    assert not any(auth._new_token().startswith("-") for _ in range(2000))
