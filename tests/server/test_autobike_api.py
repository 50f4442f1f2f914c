"""The Autobike routes: LabVIEW import with diff and save, trajectory upload and select, run import and player."""

from __future__ import annotations

import tempfile
from pathlib import Path

import pytest
from server_testkit import Served, zip_of

SESSION = "autobike-sessions/red-bike-2023-06-02-115810"
SCOOTER = "autobike-logs/escooter-test-session-01-06-data2.csv"


def _files(d: Path) -> set[Path]:
    return {p for p in d.rglob("*") if p.is_file()}


@pytest.mark.reference
def test_labview_import_preview_then_save(served: Served, shared_reference: Path) -> None:
    xml = (shared_reference / SESSION / "configuration.xml").read_bytes()
    before = served.store.latest_version()
    r = served.client.post("/api/config/import-labview", content=xml, headers={**served.op(),
                           "Content-Type": "application/xml"})
    assert r.status_code == 200, r.text
    preview = r.json()
    assert served.store.latest_version() == before  # a preview saves nothing
    changes = {c["path"]: c for c in preview["changes"]}
    assert changes["motors.steering.gearbox_ratio"]["b"] == 111
    assert changes["control.balance.kp"]["b"] == 1.3  # the escooter base has kp 1.0
    assert any("Fork Angle" in c for c in preview["contradictions"])
    r = served.client.post(f"/api/config/import-labview/{preview['import_id']}/save", headers=served.op())
    assert r.status_code == 200, r.text
    assert served.store.latest_version() == (before or 0) + 1
    assert served.runtime.config.motors.steering is not None
    assert served.runtime.config.motors.steering.gearbox_ratio == 111
    # saved once; a second save of the same preview is unknown
    again = served.client.post(f"/api/config/import-labview/{preview['import_id']}/save", headers=served.op())
    assert again.status_code == 404


def test_labview_import_refuses_bad_xml_and_viewers(served: Served) -> None:
    before = served.store.latest_version()
    r = served.client.post("/api/config/import-labview", content=b"<LVData><DBL>", headers=served.op())
    assert r.status_code == 422 and "not valid XML" in r.text
    r = served.client.post("/api/config/import-labview", content=b"<LVData/>", headers=served.viewer())
    assert r.status_code == 403
    r = served.client.post("/api/config/import-labview/0123456789abcdef/save", headers=served.op())
    assert r.status_code == 404
    assert served.store.latest_version() == before


def test_trajectory_upload_preview_select(served: Served, tmp_path: Path) -> None:
    csv = "".join(f"{i * 0.3:.2f},{0.01 * i * i:.4f},0,2.5\n" for i in range(100)).encode()
    r = served.client.post("/api/trajectories?name=../../evil name.csv", content=csv,
                           headers={**served.op(), "Content-Type": "text/csv"})
    assert r.status_code == 200, r.text
    t = r.json()
    assert t["rows"] == 100 and t["speed_min_m_s"] == t["speed_max_m_s"] == 2.5 and len(t["points"]) == 100
    assert t["name"] == "evil-name.csv" and not t["selected"]
    stored = _files(served.settings.data_dir / "trajectories")
    assert all(p.parent == served.settings.data_dir / "trajectories" for p in stored)
    listed = served.client.get("/api/trajectories", headers=served.viewer()).json()["trajectories"]
    assert [x["id"] for x in listed] == [t["id"]]
    r = served.client.post(f"/api/trajectories/{t['id']}/select", headers=served.op())
    assert r.status_code == 200, r.text
    shape = served.runtime.config.trajectory.shape
    assert shape.kind == "table" and getattr(shape, "file", "").endswith(f"{t['id']}.csv")
    assert served.runtime.config.trajectory.reference_speed_m_s == 2.5
    assert served.client.get(f"/api/trajectories/{t['id']}", headers=served.viewer()).json()["selected"]


def test_a_bad_trajectory_names_the_row_and_stores_nothing(served: Served) -> None:
    before = _files(served.settings.data_dir)
    version = served.store.latest_version()
    r = served.client.post("/api/trajectories", content=b"0,0,0,2\n1,0,0,2\n2,zero,0,2\n", headers=served.op())
    assert r.status_code == 422
    assert r.json()["detail"][0]["msg"].startswith("row 3: not numbers")
    r = served.client.post("/api/trajectories", content=b"\x00\xff" * 100, headers=served.op())
    assert r.status_code == 422 and "NUL" in r.text
    r = served.client.post("/api/trajectories", content=b"0,0,0,1\n" * (600_000), headers=served.op())
    assert r.status_code == 413  # over the server's body limit
    assert served.client.post("/api/trajectories/zzzz/select", headers=served.op()).status_code == 422
    assert served.client.post("/api/trajectories/0123456789abcdef/select", headers=served.op()).status_code == 404
    assert _files(served.settings.data_dir) == before and served.store.latest_version() == version


@pytest.mark.reference
def test_import_a_zipped_folder_list_and_play_it(served: Served, shared_reference: Path) -> None:
    folder = shared_reference / SESSION
    blob = zip_of({f"red-bike/{p.name}": p.read_bytes() for p in folder.iterdir()})
    r = served.client.post("/api/runs/import?filename=red-bike.zip", content=blob,
                           headers={**served.op(), "Content-Type": "application/zip"})
    assert r.status_code == 200, r.text
    imported = r.json()
    assert imported["rows"] == 4561 and imported["events"] == 5
    name = imported["run"]
    assert name.startswith("autobike-red-bike-")
    assert served.client.post("/api/runs/import?filename=red-bike.zip", content=blob,
                              headers=served.op()).status_code == 409  # already imported, nothing changes
    runs = served.client.get("/api/runs", headers=served.viewer()).json()["runs"]
    run = next(x for x in runs if x["name"] == name)
    assert run["kind"] == "imported" and run["duration_s"] == pytest.approx(45.6, abs=0.05)
    assert "Read Encoder" in (run["last_stop_reason"] or "")
    assert run["max_roll_deg"] > 1.0 and run["distance_m"] > 10.0
    # the player: index, a plot, the scrub frame and the map line
    idx = served.client.get(f"/api/runs/{name}/player", headers=served.viewer()).json()
    assert idx["estimate_topic"] == "/onboard/estimate" and idx["t_end_s"] > 45
    s = served.client.get(f"/api/runs/{name}/series", params={"topic": "/imu", "fields": "gyro_rad_s"},
                          headers=served.viewer())
    assert s.status_code == 422 and "name.0" in s.text  # a vector: ask for one element
    s = served.client.get(f"/api/runs/{name}/series",
                          params={"topic": "/imu", "fields": "gyro_rad_s.0,accel_m_s2.1", "max_points": 100},
                          headers=served.viewer())
    assert s.status_code == 200 and len(s.json()["fields"]["gyro_rad_s.0"]) <= 100
    s = served.client.get(f"/api/runs/{name}/series",
                          params={"topic": "/onboard/estimate", "fields": "roll_rad,steer_rad", "max_points": 500,
                                  "t0": 10, "t1": 20}, headers=served.viewer()).json()
    assert 400 <= len(s["t_s"]) <= 500 and s["t_s"][0] >= 10 and s["t_s"][-1] <= 20
    f = served.client.get(f"/api/runs/{name}/frame", params={"t_s": 15.0}, headers=served.viewer()).json()
    assert f["messages"]["/onboard/estimate"]["t_s"] <= 15.0 and "/imu" in f["messages"]
    track = served.client.get(f"/api/runs/{name}/track", headers=served.viewer()).json()
    assert len(track["x_m"]) > 100 and track["gnss"]
    # replay it with the current config: a new run with the figures
    rep = served.client.post(f"/api/runs/{name}/replay", headers=served.op())
    assert rep.status_code == 200, rep.text
    assert rep.json()["samples"] > 1000
    names = {x["name"] for x in served.client.get("/api/runs", headers=served.viewer()).json()["runs"]}
    assert rep.json()["run"] in names
    assert any(x["kind"] == "replayed" for x in served.client.get("/api/runs", headers=served.viewer()).json()["runs"])


@pytest.mark.parametrize(
    ("entries", "message"),
    [
        ({"../evil.csv": b"x"}, "'..'"),
        ({"a/../../evil.csv": b"x"}, "'..'"),
        ({"/etc/passwd": b"x"}, "absolute"),
        ({"C:/x.csv": b"x"}, "Windows"),
        ({"a/b/c/data.csv": b"x"}, "deeper"),
        ({"bomb.csv": b"0" * 5_000_000}, "compresses"),
    ],
)
def test_unsafe_zips_are_refused_and_leave_nothing(served: Served, entries: dict[str, bytes], message: str) -> None:
    before = _files(served.settings.data_dir)
    r = served.client.post("/api/runs/import?filename=x.zip", content=zip_of(entries), headers=served.op())
    assert r.status_code == 422, r.text
    assert message in r.text
    assert _files(served.settings.data_dir) == before
    assert not list(served.settings.data_dir.glob(".import-*"))


def test_bad_logs_are_refused_and_leave_nothing(served: Served) -> None:
    before = _files(served.settings.data_dir)
    for body, message in (
        (b"a,b\n1,2\n", "missing column"),
        (b"\x00\x01\x02\x03" * 64, "NUL"),
        (b"PK\x03\x04 not really a zip", "not a zip file"),
    ):
        r = served.client.post("/api/runs/import?filename=data.csv", content=body, headers=served.op())
        assert r.status_code == 422, r.text
        assert message in r.text
        assert str(served.settings.data_dir) not in r.text  # no server paths in the answer
        assert tempfile.gettempdir() not in r.text  # nor where the upload was staged
        assert all("/" not in d.get("source", "") for d in r.json()["detail"]), r.text
    r = served.client.post("/api/runs/import", content=b"x" * (5 * 1024 * 1024), headers=served.op())
    assert r.status_code == 413
    assert served.client.post("/api/runs/import", content=b"x", headers=served.viewer()).status_code == 403
    assert _files(served.settings.data_dir) == before
    assert served.client.get("/api/runs/..%2Fetc/player", headers=served.viewer()).status_code in (404, 422)


def test_the_openapi_document_has_the_routes_and_models(served: Served) -> None:
    doc = served.client.get("/openapi.json").json()
    for path in ("/api/config/import-labview", "/api/trajectories", "/api/runs", "/api/runs/import",
                 "/api/runs/{name}/player", "/api/runs/{name}/series", "/api/runs/{name}/frame"):
        assert path in doc["paths"], path
    for model in ("LabviewImportPreview", "TrajectoryPreview", "RunsResponse", "PlayerIndex", "FrameResponse"):
        assert model in doc["components"]["schemas"], model
    body = doc["paths"]["/api/runs/import"]["post"]["requestBody"]["content"]
    assert "application/zip" in body and "text/csv" in body
