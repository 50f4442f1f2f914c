"""Live Foxglove: the bus's recorded topics over the Foxglove WebSocket protocol (``foxglove-sdk``).

``FoxgloveLive`` taps the topic bus like the recorder (every message of every recorded
topic, in order, in a bounded queue, so it never slows the loop or the publisher), and
logs each message on a channel of its own ``foxglove.Context`` served by the SDK's
WebSocket server (subprotocol ``foxglove.websocket.v1``). Channels are made on a topic's
first message from ``topics.channel_spec``, exactly as the recorder makes its MCAP
channels: same topic, schema name, JSON schema, encodings and metadata, log time in Unix
epoch nanoseconds from the same ``epoch_ns``; the payload is the same JSON bytes. So a
Foxglove layout made on a recording works live, and the other way round.

The protocol has no authentication: whoever reaches the port sees every topic. The
server binds to loopback unless ``allow_remote`` is given explicitly.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from core.config import ScooterdeckConfig
from core.netaddr import is_loopback
from core.runtime.bus import Tap, TopicBus
from core.runtime.topics import TOPIC_BY_NAME, channel_spec

if TYPE_CHECKING:
    import foxglove
    from foxglove.websocket import WebSocketServer

POLL_S = 0.005  # how often the bridge thread looks at its tap when it was empty
BACKLOG_MESSAGES = 4096  # per client, in the SDK; the oldest data message goes first when full


class FoxgloveLive:
    """The SDK's Foxglove WebSocket server fed from the bus (``start()``, ``stop()``, ``port``)."""

    def __init__(
        self,
        bus: TopicBus,
        config: Callable[[], ScooterdeckConfig],
        epoch_ns: int,
        *,
        host: str = "127.0.0.1",
        port: int = 8765,
        allow_remote: bool = False,
        name: str = "scooterdeck",
    ) -> None:
        if not is_loopback(host) and not allow_remote:
            raise ValueError(
                f"refusing to serve Foxglove on {host}: the Foxglove WebSocket protocol has no "
                "authentication, so anyone who reaches the port sees every topic; bind to loopback "
                "or allow a remote bind explicitly"
            )
        self.bus = bus
        self.config = config
        self.epoch_ns = epoch_ns
        self.host = host
        self.requested_port = port
        self.name = name
        self.messages = 0
        self._tap: Tap | None = None
        self._server: WebSocketServer | None = None
        self._context: foxglove.Context | None = None
        self._channels: dict[tuple[str, str], foxglove.Channel] = {}
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    @property
    def port(self) -> int:
        if self._server is None:
            raise RuntimeError("the Foxglove server is not running")
        return int(self._server.port)

    @property
    def dropped(self) -> int:
        """Messages the bridge fell too far behind to forward (its tap's overflow)."""
        return 0 if self._tap is None else self._tap.dropped

    def start(self) -> FoxgloveLive:
        import foxglove

        self._context = foxglove.Context()
        self._server = foxglove.start_server(
            name=self.name, host=self.host, port=self.requested_port, context=self._context,
            message_backlog_size=BACKLOG_MESSAGES,
        )
        self._tap = self.bus.tap([t.name for t in TOPIC_BY_NAME.values() if t.recorded], maxlen=50_000)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="foxglove-live", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None
        if self._tap is not None:
            self._tap.close()
            self._tap = None
        if self._server is not None:
            self._server.stop()
            self._server = None
        for channel in self._channels.values():
            channel.close()
        self._channels.clear()

    def __enter__(self) -> FoxgloveLive:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ---------------------------------------------------------------- the bridge thread
    def _run(self) -> None:
        while not self._stop.is_set():
            tap = self._tap
            if tap is None:
                return
            batch = tap.drain(5000)
            for env in batch:
                channel = self._channels.get((env.topic, env.model_name))
                if channel is None:
                    channel = self._channel(env.topic, env.model_name)
                if channel.has_sinks():  # no client subscribed: no JSON made for it here
                    channel.log(env.json, log_time=max(0, self.epoch_ns + round(env.t_s * 1e9)))
                    self.messages += 1
            if not batch:
                self._stop.wait(POLL_S)

    def _channel(self, topic: str, model_name: str) -> Any:
        import foxglove

        spec = channel_spec(topic, model_name, self.config().tasks)
        channel = foxglove.Channel(
            topic,
            schema=foxglove.Schema(name=spec.schema_name, encoding=spec.schema_encoding, data=spec.schema),
            message_encoding=spec.message_encoding,
            context=self._context,
            metadata=spec.metadata,
        )
        self._channels[(topic, model_name)] = channel
        return channel
