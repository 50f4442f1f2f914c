"""The MCAP recorder: contents, crash recovery (truncation and SIGKILL), quota, full or read-only disk, CSV."""

from __future__ import annotations

import contextlib
import csv
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import jsonschema
import pytest
import yaml
from mcap.reader import make_reader
from mcap.writer import Writer
from runtime_testkit import (
    REPO,
    FakePipeline,
    FakeWorld,
    escooter_config,
    fake_drivers,
    read_messages,
    wait_until,
)

from core.config import config_to_data, parse_config
from core.messages import LoopStats, SupervisorState
from core.runtime.bus import TopicBus
from core.runtime.csv_export import THESIS_COLUMNS, export_csv
from core.runtime.loop import SteppedClock
from core.runtime.recorder import (
    Recorder,
    enforce_quota,
    has_footer,
    list_runs,
    recover_directory,
    recover_file,
    run_path,
)
from core.runtime.runtime import Runtime

S = SupervisorState
HERE = Path(__file__).resolve().parent


def run_fake(tmp: Path, seconds: float = 3.0, flush_s: float = 1.0, **kw: Any) -> tuple[Runtime, FakeWorld]:
    cfg = escooter_config()
    cfg = cfg.model_copy(update={"tasks": cfg.tasks.model_copy(update={"recorder_flush_period_s": flush_s})})
    world = FakeWorld()
    clock = SteppedClock()
    world.clock = clock
    rt = Runtime(cfg, data_dir=tmp, drivers=fake_drivers(world), pipeline=FakePipeline(cfg, world),
                 isolation="thread", clock=clock, fsync=False, config_version=7, **kw)
    rt.start()
    wait_until(lambda: rt.bus.latest("/estimate") is not None)
    rt.start_run(2.0)
    t0 = rt.now()
    wait_until(lambda: rt.now() >= t0 + seconds)
    return rt, world


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("run")
    rt, _ = run_fake(tmp, seconds=6.0, flush_s=0.05)  # many small chunks
    rt.stop_run()
    rt.wait_for_state(S.READY)
    rt.stop()
    (run,) = rt.run_recording_paths  # the run has a file of its own
    return run


def test_one_valid_mcap_per_run_with_schemas_config_and_attachment(finished_run: Path) -> None:
    assert has_footer(finished_run)
    with finished_run.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count > 1000
        chunks = summary.chunk_indexes
        # flushed every 0.05 s of wall time while the (virtual) loop ran 6 s: several chunks
        assert len(chunks) >= 2 and all(c.compression == "zstd" for c in chunks)
        for ch in summary.channels.values():
            schema = summary.schemas[ch.schema_id]
            assert ch.message_encoding == "json" and schema.encoding == "jsonschema"
        names = {summary.channels[c].topic: summary.schemas[summary.channels[c].schema_id].name
                 for c in summary.channels}
        assert names["/tf"] == "foxglove.FrameTransform" and names["/log"] == "foxglove.Log"
        assert names["/estimate"] == "scooterdeck.LeanSteerEstimate"
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        attachments = list(reader.iter_attachments())
    cfg = escooter_config()
    cfg = cfg.model_copy(update={"tasks": cfg.tasks.model_copy(update={"recorder_flush_period_s": 0.05})})
    assert meta["scooterdeck.config"]["version"] == "7"
    assert json.loads(meta["scooterdeck.config"]["document"]) == config_to_data(cfg)
    assert meta["scooterdeck.run"]["vehicle_kind"] == "escooter"
    (att,) = [a for a in attachments if a.name == "config.yaml"]
    assert parse_config(yaml.safe_load(att.data)) == cfg


def test_every_recorded_message_validates_against_its_channel_schema(finished_run: Path) -> None:
    with finished_run.open("rb") as f:
        reader = make_reader(f)
        validators: dict[int, Any] = {}
        counts: dict[str, int] = {}
        for schema, channel, message in reader.iter_messages():
            assert schema is not None
            v = validators.get(channel.id)
            if v is None:
                v = validators[channel.id] = jsonschema.Draft202012Validator(json.loads(schema.data))
            v.validate(json.loads(message.data))
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    for topic in ("/imu", "/steering", "/drive", "/estimate", "/controller", "/cmd/drive", "/loop/cycle",
                  "/supervisor/events", "/supervisor/state", "/loop", "/tf", "/log"):
        assert counts.get(topic, 0) > 0, topic


@pytest.mark.reference
def test_foxglove_channels_validate_against_the_shared_schemas(finished_run: Path, shared_reference: Path) -> None:
    schemas = {n: json.loads((shared_reference / "foxglove-schemas" / f"{n}.json").read_text())
               for n in ("FrameTransform", "Log")}
    validators = {n: jsonschema.Draft202012Validator(v) for n, v in schemas.items()}
    msgs = read_messages(finished_run, ["/tf", "/log"])
    assert {t for t, _ in msgs} == {"/tf", "/log"}
    for topic, m in msgs:
        validators["FrameTransform" if topic == "/tf" else "Log"].validate(m)


def _copy_truncated(src: Path, dst: Path, size: int) -> Path:
    dst.write_bytes(src.read_bytes()[:size])
    return dst


def test_truncated_files_recover_every_complete_chunk(finished_run: Path, tmp_path: Path) -> None:
    full = read_messages(finished_run)
    size = finished_run.stat().st_size
    recovered_counts = []
    for frac in (0.05, 0.3, 0.55, 0.8, 0.97):
        cut = _copy_truncated(finished_run, tmp_path / f"cut{int(frac * 100)}.mcap", int(size * frac))
        assert not has_footer(cut)
        with cut.open("rb") as f, pytest.raises(Exception):  # noqa: B017 - mcap refuses it
            make_reader(f).get_summary()
        report = recover_file(cut)
        if report.deleted:
            assert not cut.exists()
            recovered_counts.append(0)
            continue
        assert has_footer(cut)
        got = read_messages(cut)
        assert got == full[: len(got)]  # a prefix, nothing altered
        recovered_counts.append(len(got))
        with cut.open("rb") as f:
            meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
        assert meta["scooterdeck.recovery"]["recovered"] == "true"
        assert "scooterdeck.config" in meta
    assert recovered_counts == sorted(recovered_counts) and recovered_counts[-1] > recovered_counts[1] > 0
    infos = {i.name: i for i in list_runs(tmp_path)}
    assert all(i.recovered for i in infos.values())


WRITER_SCRIPT = """
import sys, time
sys.path[:0] = [{repo!r}]
from pathlib import Path
from core.config import load_config
from core.messages import LoopStats
from core.runtime.bus import TopicBus
from core.runtime.recorder import Recorder
cfg = load_config(Path({repo!r}) / "configs" / "escooter.yaml")
bus = TopicBus()
t0 = time.monotonic()
rec = Recorder(Path({out!r}), cfg, config_version=1, epoch_ns=time.time_ns(), flush_period_s=0.5)
rec.start(bus.tap())
print(rec.path, flush=True)
i = 0
while True:
    t = time.monotonic() - t0
    bus.publish("/loop", LoopStats(t_s=t, cycles=i, period_s=0.001, lateness_p50_s=0, lateness_p99_s=0,
                                  lateness_max_s=0, compute_p99_s=0, overruns=0, consecutive_overruns=0))
    i += 1
    time.sleep(0.001)
"""


@pytest.mark.slow
def test_writer_killed_with_sigkill_loses_at_most_a_second(tmp_path: Path) -> None:
    script = WRITER_SCRIPT.format(repo=str(REPO), out=str(tmp_path))
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    path = Path(proc.stdout.readline().strip())
    t_start = time.monotonic()
    time.sleep(2.5)
    kill_elapsed = time.monotonic() - t_start  # the child started its clock just before this
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert path.exists() and not has_footer(path)
    reports = recover_directory(tmp_path)
    assert [r.name for r in reports] == [path.stem] and not reports[0].deleted
    msgs = [m for t, m in read_messages(path) if t == "/loop"]
    assert msgs and [m["cycles"] for m in msgs] == list(range(len(msgs)))  # no gaps, no damage
    lost_s = kill_elapsed - msgs[-1]["t_s"]
    assert lost_s <= 1.0, f"lost {lost_s:.2f} s"
    assert list_runs(tmp_path)[0].recovered


def _old_run(directory: Path, name: str, size: int, age_s: float) -> Path:
    path = directory / f"{name}.mcap"
    with path.open("wb") as f:
        w = Writer(f)
        w.start()
        w.add_attachment(0, 0, "pad", "application/octet-stream", os.urandom(size))
        w.finish()
    t = time.time() - age_s
    os.utime(path, (t, t))
    return path


def test_quota_deletes_the_oldest_first_never_the_active(tmp_path: Path) -> None:
    old = [_old_run(tmp_path, f"old{i}", 200_000, age_s=1000 - i) for i in range(5)]
    events: list[tuple[str, str]] = []
    bus = TopicBus()
    rec = Recorder(tmp_path, escooter_config(), config_version=None, epoch_ns=0, quota_bytes=700_000,
                   min_free_bytes=0, on_event=lambda lvl, txt: events.append((lvl, txt)), fsync=False)
    assert rec.start(bus.tap())
    left = sorted(p.stem for p in tmp_path.glob("*.mcap"))
    assert rec.path is not None and rec.path.stem in left
    assert [p.stem for p in old if p.exists()] == ["old2", "old3", "old4"]  # the two oldest went
    assert sum("deleted to stay within the disk quota" in t for _, t in events) == 2
    # the active run alone beyond the quota: recording stops, nothing of it is deleted
    deleted, why = enforce_quota(tmp_path, 1000, 0, active=rec.path)
    assert why is not None and rec.path.exists() and "old4" in deleted
    rec.stop()


def test_recording_stops_at_the_quota_but_control_goes_on(tmp_path: Path) -> None:
    rt, world = run_fake(tmp_path, seconds=2.0, quota_bytes=30_000, min_free_bytes=0)
    try:
        wait_until(lambda: rt.recorder is not None and rt.recorder.failed is not None, what="recording stop")
        writes = len(world.writes)
        t0 = rt.now()
        wait_until(lambda: rt.now() > t0 + 1.0)
        assert rt.status().state == S.RUNNING and len(world.writes) > writes
        reasons = [e.reason for e in rt.events()]
        assert any("recording stopped" in r and "quota" in r for r in reasons)
        logs = [env.message for env in [rt.bus.latest("/log")] if env is not None]
        assert logs and "recording stopped" in logs[0].message  # type: ignore[attr-defined]
    finally:
        rt.stop()


@contextlib.contextmanager
def tmpfs(path: Path, size: str, *options: str) -> Iterator[Path]:
    path.mkdir()
    opts = ",".join((f"size={size}", *options))
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(path)], capture_output=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.decode().strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)


def test_full_disk_stops_recording_with_an_event_not_control(tmp_path: Path) -> None:
    with tmpfs(tmp_path / "small", "300k") as small:
        rt, world = run_fake(small, seconds=1.0, min_free_bytes=0)
        try:
            wait_until(lambda: rt.recorder is not None and rt.recorder.failed is not None, timeout_s=30,
                       what="the disk to fill")
            assert rt.recorder is not None and "No space left" in (rt.recorder.failed or "")
            writes = len(world.writes)
            t0 = rt.now()
            wait_until(lambda: rt.now() > t0 + 1.0)
            assert rt.status().state == S.RUNNING and len(world.writes) > writes
            ev = [e for e in rt.events() if e.source == "recorder"]
            assert ev and "No space left" in ev[-1].reason
        finally:
            rt.stop()


def test_disk_floor_stops_recording_before_the_disk_is_full(tmp_path: Path) -> None:
    with tmpfs(tmp_path / "small", "2m") as small:
        rt, _ = run_fake(small, seconds=1.0, min_free_bytes=1_950_000)
        try:
            wait_until(lambda: rt.recorder is not None and rt.recorder.failed is not None, timeout_s=30)
            assert "floor" in (rt.recorder.failed or "")  # type: ignore[union-attr]
            assert rt.status().state == S.RUNNING
        finally:
            rt.stop()


def test_unwritable_directory_starts_without_recording(tmp_path: Path) -> None:
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("a file where the data directory should be")
    rt, world = run_fake(blocker / "runs", seconds=0.5)
    try:
        assert rt.recorder is not None and rt.recorder.failed is not None
        assert rt.status().state == S.RUNNING and world.writes
        assert any("recording not started" in e.reason for e in rt.events())
    finally:
        rt.stop()


def test_read_only_filesystem_starts_without_recording(tmp_path: Path) -> None:
    with tmpfs(tmp_path / "ro", "1m", "ro") as ro:
        rt, world = run_fake(ro, seconds=0.5, min_free_bytes=0)
        try:
            assert rt.recorder is not None and "Read-only" in (rt.recorder.failed or "")
            assert rt.status().state == S.RUNNING and world.writes
        finally:
            rt.stop()


def test_csv_export_one_row_per_control_cycle(finished_run: Path, tmp_path: Path) -> None:
    out = export_csv(finished_run, tmp_path / "run.csv")
    with out.open(newline="") as f:
        rows = list(csv.reader(f))
    assert tuple(rows[0]) == THESIS_COLUMNS
    cycles = [m for _, m in read_messages(finished_run, ["/loop/cycle"])]
    assert len(rows) - 1 == len(cycles)
    col = {name: i for i, name in enumerate(rows[0])}
    times = [float(r[col["Time (ms)"]]) for r in rows[1:]]
    assert times == sorted(times) and times[0] == pytest.approx(cycles[0]["t_s"] * 1000)
    speeds = [float(r[col["State Estimate Velocity (m/s)"]]) for r in rows[1:]]
    assert max(speeds) == pytest.approx(2.0, abs=0.05)
    iters = [int(r[col["State Estimator Iterations"]]) for r in rows[1:]]
    assert iters == [c["cycle"] for c in cycles]


@pytest.mark.reference
def test_csv_header_is_the_thesis_log_header(shared_reference: Path) -> None:
    log = next((shared_reference / "autobike-logs").glob("*.csv"))
    with log.open(newline="") as f:
        header = next(csv.reader(f))
    assert tuple(header) == THESIS_COLUMNS


def test_run_names_cannot_leave_the_directory(tmp_path: Path) -> None:
    for bad in ("../etc/passwd", "a/b", "..", ".hidden", "", "x" * 200, "a\x00b"):
        with pytest.raises(ValueError):
            run_path(tmp_path, bad)
    assert run_path(tmp_path, "20250101-120000-escooter").parent == tmp_path.resolve()


def test_loopstats_round_trip_through_the_recorder(tmp_path: Path) -> None:
    bus = TopicBus()
    rec = Recorder(tmp_path, escooter_config(), config_version=None, epoch_ns=10**18, fsync=False)
    assert rec.start(bus.tap())
    sent = [LoopStats(t_s=i * 0.05, cycles=5, period_s=0.01, lateness_p50_s=1e-5, lateness_p99_s=2e-5,
                      lateness_max_s=3e-5, compute_p99_s=1e-4, overruns=0, consecutive_overruns=0)
            for i in range(100)]
    for m in sent:
        bus.publish("/loop", m)
    rec.stop()
    assert rec.path is not None
    with rec.path.open("rb") as f:
        got = [(msg.log_time, LoopStats.model_validate_json(msg.data))
               for _, _, msg in make_reader(f).iter_messages(topics=["/loop"])]
    assert [m for _, m in got] == sent
    assert got[1][0] - got[0][0] == 50_000_000 and got[0][0] == 10**18
