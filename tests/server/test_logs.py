"""Logs over REST: list, download with Range (resumable), CSV, delete; names never leave the data dir."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import pytest
from server_testkit import Served

from core.messages import SupervisorState


def make_log(served: Served, name: str, size: int) -> bytes:
    data = os.urandom(size)
    (served.runtime.runs_dir / f"{name}.mcap").write_bytes(data)
    return data


def test_list_download_and_resume_with_range(served: Served) -> None:
    data = make_log(served, "20250101-120000-escooter", 300_000)
    logs = served.client.get("/api/logs", headers=served.viewer()).json()["logs"]
    assert [(e["name"], e["size_bytes"], e["active"]) for e in logs] == [("20250101-120000-escooter", 300_000, False)]
    url = "/api/logs/20250101-120000-escooter"
    full = served.client.get(url, headers=served.viewer())
    assert full.status_code == 200 and full.content == data
    assert full.headers["accept-ranges"] == "bytes"
    assert 'filename="20250101-120000-escooter.mcap"' in full.headers["content-disposition"]
    # a download broken after 100 000 bytes resumes from there
    part = served.client.get(url, headers={**served.viewer(), "Range": "bytes=100000-"})
    assert part.status_code == 206
    assert part.headers["content-range"] == "bytes 100000-299999/300000"
    assert data[:100_000] + part.content == data
    # If-Range with the file's ETag keeps the range; a changed file sends it whole
    etag = full.headers["etag"]
    same = served.client.get(url, headers={**served.viewer(), "Range": "bytes=0-9", "If-Range": etag})
    assert same.status_code == 206 and same.content == data[:10]
    stale = served.client.get(url, headers={**served.viewer(), "Range": "bytes=0-9", "If-Range": '"other"'})
    assert stale.status_code == 200 and len(stale.content) == 300_000


@pytest.mark.parametrize(("header", "status"), [("bytes=400000-", 416), ("bytes=abc", 400), ("lines=0-5", 400)])
def test_bad_ranges_are_4xx(served: Served, header: str, status: int) -> None:
    make_log(served, "run-a", 1000)
    r = served.client.get("/api/logs/run-a", headers={**served.viewer(), "Range": header})
    assert r.status_code == status


def test_csv_export(served: Served) -> None:
    make_log(served, "run-b", 100)
    r = served.client.get("/api/logs/run-b/csv", headers=served.viewer())
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    assert r.text.splitlines()[0] == "t_s,roll_rad"


def test_delete_needs_operator_and_never_the_active_recording(served: Served) -> None:
    make_log(served, "run-c", 100)
    assert served.client.delete("/api/logs/run-c", headers=served.viewer()).status_code == 403
    r = served.client.delete("/api/logs/run-c", headers=served.op())
    assert r.status_code == 200 and r.json() == {"deleted": "run-c"}
    assert not (served.runtime.runs_dir / "run-c.mcap").exists()
    assert served.client.delete("/api/logs/run-c", headers=served.op()).status_code == 404
    # the active recording
    lease = served.acquire()
    assert served.client.post("/api/run/start", json={"lease": lease}, headers=served.op()).status_code == 200
    active = served.runtime.active_run
    assert active is not None
    for method, url in (("DELETE", f"/api/logs/{active}"), ("GET", f"/api/logs/{active}"),
                        ("GET", f"/api/logs/{active}/csv")):
        r = served.client.request(method, url, headers=served.op())
        assert r.status_code == 409 and "recorded" in r.json()["detail"], (method, url)
    assert (served.runtime.runs_dir / f"{active}.mcap").exists()


@pytest.mark.parametrize(
    "name",
    ["..", "...", "..%2F..%2Fetc%2Fpasswd", "%2Fetc%2Fpasswd", "a%00b", ".hidden", "a..b", "run%5C..%5Cx",
     "x" * 129, "%2E%2E", "run-a%2F..%2F..%2Ftokens.json", "con%20fig", "~root"],
)
def test_path_traversal_never_leaves_the_data_dir(served: Served, name: str) -> None:
    secret = served.settings.data_dir.parent / "secret.mcap"
    secret.write_bytes(b"top secret")
    make_log(served, "run-a", 10)
    for method, suffix in (("GET", ""), ("GET", "/csv"), ("DELETE", "")):
        r = served.client.request(method, f"/api/logs/{name}{suffix}", headers=served.op())
        assert r.status_code in (404, 405, 422), (name, suffix, r.status_code, r.text)
        assert b"top secret" not in r.content
    assert secret.exists() and (served.runtime.runs_dir / "run-a.mcap").exists()


def test_a_symlink_out_of_the_data_dir_is_not_served(served: Served, tmp_path: Path) -> None:
    outside = tmp_path / "outside.mcap"
    outside.write_bytes(b"outside data")
    (served.runtime.runs_dir / "link.mcap").symlink_to(outside)
    r = served.client.get("/api/logs/link", headers=served.viewer())
    assert r.status_code == 404 and b"outside data" not in r.content


def test_estop_during_a_log_download(served: Served) -> None:
    """A client reading a big download slowly does not hold up the e-stop."""
    data = make_log(served, "big", 8 * 1024 * 1024)
    received = bytearray()
    started = threading.Event()

    def download() -> None:
        with served.client.stream("GET", "/api/logs/big", headers=served.viewer()) as r:
            for chunk in r.iter_bytes(65536):
                received.extend(chunk)
                started.set()
                time.sleep(0.005)

    t = threading.Thread(target=download)
    t.start()
    assert started.wait(5)
    r = served.client.post("/api/estop", json={"reason": "during download"})
    assert r.status_code == 200 and served.runtime.state == SupervisorState.ESTOP
    assert len(received) < len(data)  # the download was still going
    t.join(30)
    assert bytes(received) == data
