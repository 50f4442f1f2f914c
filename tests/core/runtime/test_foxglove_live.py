"""Live Foxglove: a client speaking the Foxglove WebSocket protocol gets the recorder's channels, schemas and messages.

The client is written here from the protocol's documentation (Foxglove WebSocket
protocol v1: JSON ``serverInfo``/``advertise``, the client's ``subscribe``, binary
message-data frames ``0x01 | u32 subscription | u64 log time ns | payload``), with the
``websockets`` package: nothing of the SDK is used on the client side. It offers both
names of that protocol, as Foxglove does: ``foxglove.websocket.v1`` (the ws-protocol
spec) and ``foxglove.sdk.v1``, the only one foxglove-sdk 0.30's server accepts.
"""

from __future__ import annotations

import json
import struct
import time
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader
from runtime_testkit import escooter_config
from websockets.sync.client import connect

from core.runtime.foxglove_live import FoxgloveLive
from core.runtime.runtime import Runtime

pytestmark = pytest.mark.timeout(90)
SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]
WANTED = ("/tf", "/estimate")


def _collect(port: int, seconds: float) -> tuple[dict[str, dict[str, Any]], dict[str, list[tuple[int, bytes]]]]:
    """Connect, subscribe to WANTED once advertised, and gather messages for ``seconds``."""
    channels: dict[str, dict[str, Any]] = {}
    received: dict[str, list[tuple[int, bytes]]] = {t: [] for t in WANTED}
    by_sub: dict[int, str] = {}
    with connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, open_timeout=10) as ws:  # type: ignore[arg-type]
        assert ws.subprotocol in SUBPROTOCOLS
        first = json.loads(ws.recv(timeout=10))
        assert first["op"] == "serverInfo"
        deadline = time.monotonic() + 15
        end: float | None = None
        while True:
            now = time.monotonic()
            if end is not None and now >= end:
                break
            assert now < deadline or end is not None, f"advertised only {sorted(channels)}"
            try:
                frame = ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg["op"] == "advertise":
                    for ch in msg["channels"]:
                        if ch["topic"] in WANTED and ch["topic"] not in channels:
                            channels[ch["topic"]] = ch
                            sub = len(by_sub) + 1
                            by_sub[sub] = ch["topic"]
                            subscription = {"id": sub, "channelId": ch["id"]}
                            ws.send(json.dumps({"op": "subscribe", "subscriptions": [subscription]}))
                    if end is None and all(t in channels for t in WANTED):
                        end = time.monotonic() + seconds
                continue
            assert frame[0] == 0x01, f"binary opcode {frame[0]}"
            sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
            received[by_sub[sub_id]].append((log_time, bytes(frame[13:])))
    return channels, received


def _recording(paths: list[Path]) -> tuple[dict[str, Any], dict[str, list[tuple[int, bytes]]]]:
    schemas: dict[str, Any] = {}
    messages: dict[str, list[tuple[int, bytes]]] = {t: [] for t in WANTED}
    for path in paths:
        with path.open("rb") as f:
            for schema, channel, message in make_reader(f).iter_messages(topics=list(WANTED)):
                assert schema is not None
                schemas[channel.topic] = (schema.name, schema.encoding, schema.data, channel.message_encoding,
                                          dict(channel.metadata))
                messages[channel.topic].append((message.log_time, bytes(message.data)))
    return schemas, messages


def test_a_foxglove_client_receives_tf_and_estimate_as_recorded(tmp_path: Path) -> None:
    cfg = escooter_config()
    rt = Runtime(cfg, data_dir=tmp_path, isolation="thread", fsync=False)
    rt.start()
    try:
        with FoxgloveLive(rt.bus, lambda: rt.config, rt.epoch_ns, host="127.0.0.1", port=0) as live:
            assert live.port > 0
            channels, received = _collect(live.port, 2.0)
            assert live.dropped == 0
    finally:
        rt.stop()
    schemas, recorded = _recording(rt.recording_paths)
    for topic in WANTED:
        ch = channels[topic]
        name, encoding, data, message_encoding, metadata = schemas[topic]
        # the recorder's channel, as advertised live
        assert (ch["schemaName"], ch["encoding"]) == (name, message_encoding)
        assert ch.get("schemaEncoding", "jsonschema") == encoding == "jsonschema"
        assert json.loads(ch["schema"]) == json.loads(data)
        got = received[topic]
        assert len(got) > 50, f"{topic}: {len(got)} messages in 2 s"
        # every message recorded while the client was subscribed came live, byte for byte, with
        # the same log time (50 ms margins: /tf interleaves two frames stamped on their own)
        lo, hi = min(got)[0] + 50_000_000, max(got)[0] - 50_000_000
        live_window = sorted(m for m in got if lo <= m[0] <= hi)
        assert live_window == sorted(m for m in recorded[topic] if lo <= m[0] <= hi)
        assert len(live_window) > 50
        assert metadata["nominal_rate_hz"] == "100"
    assert channels["/tf"]["schemaName"] == "foxglove.FrameTransform"
    # at their rates: the recorder's, as checked above; /tf is the estimate's pose, stamped with
    # the estimate's time, at most one per control period (the host thins it to 100 Hz); timing
    # itself is measured in bench/bench_foxglove.py, not here
    est = sorted(t for t, _ in received["/estimate"])
    lo, hi = est[0], est[-1]
    frames: dict[str, set[int]] = {}
    for t, data in received["/tf"]:
        if lo <= t <= hi:
            frames.setdefault(json.loads(data)["child_frame_id"], set()).add(t)
    assert set(frames) == {"base_link", "truth/base_link"}
    assert frames["base_link"] <= set(est) and len(frames["base_link"]) > 50
    assert len(frames["truth/base_link"]) > 50


def test_a_non_loopback_bind_is_refused_unless_allowed() -> None:
    from core.runtime.bus import TopicBus

    with pytest.raises(ValueError, match="no authentication"):
        FoxgloveLive(TopicBus(), escooter_config, 0, host="0.0.0.0")
    FoxgloveLive(TopicBus(), escooter_config, 0, host="0.0.0.0", allow_remote=True)  # not started
