"""A live view of the run in Foxglove: the Foxglove WebSocket protocol served on the loopback interface.

``foxglove-sdk`` runs the server (its own Rust threads); this class only announces the topics of
``runtime.foxglove_topics`` and logs the messages the flight recorder's writer thread hands it, so no
Foxglove work runs on the control thread. Loopback only: the protocol has no authentication, so a
remote operator reaches it through an SSH tunnel (``ssh -L 8765:127.0.0.1:8765 robot``).
"""
from __future__ import annotations

import logging

import foxglove

from runtime.arguments import check_foxglove_port
from runtime.foxglove_topics import Message, TopicSchema, topic_table

log = logging.getLogger(__name__)
HOST = "127.0.0.1"


class LiveView:
    """A Foxglove WebSocket server on 127.0.0.1 with every topic of the view announced up front."""

    def __init__(self, port: int = 8765, name: str = "guidewalk-run") -> None:
        check_foxglove_port(port)
        self._context = foxglove.Context()
        self._stats = {"published": 0, "errors": 0}
        self._server = foxglove.start_server(name=name, host=HOST, port=port, context=self._context)
        # announced before the first tick, so a client subscribes to a topic before it first carries data
        self._channels = {topic: self._channel(topic, schema) for topic, schema in topic_table().items()}
        self.port = self._server.port
        log.info("foxglove live view on ws://%s:%d", HOST, self.port)

    @property
    def url(self) -> str:
        return f"ws://{HOST}:{self.port}"

    def _channel(self, topic: str, schema: TopicSchema) -> foxglove.Channel:
        return foxglove.Channel(topic, schema=foxglove.Schema(name=schema.name, encoding=schema.encoding,
                                                              data=schema.data),
                                message_encoding=schema.message_encoding, context=self._context)

    def publish(self, messages: list[Message], log_ns: int) -> None:
        """Log already-encoded messages; never raises (a viewer must not break the recording)."""
        for topic, _, payload in messages:
            try:
                self._channels[topic].log(payload, log_time=log_ns)
                self._stats["published"] += 1
            except Exception:  # noqa: BLE001 - counted, shown in the run's summary
                self._stats["errors"] += 1

    @property
    def stats(self) -> dict:
        return {"url": self.url, **self._stats}

    def close(self) -> None:
        """Stop the server (idempotent)."""
        server, self._server = self._server, None
        if server is not None:
            server.stop()
