"""The zenoh side of every service: config from file plus overrides, typed publish, subscribe.

This module and the ``main.py`` shells are the only places that touch zenoh.
"""

from __future__ import annotations

import json
import logging
import queue
from dataclasses import dataclass, field
from typing import Any

import zenoh
from pydantic import BaseModel

from rfidnav.schemas.topics import Topic, topic

log = logging.getLogger(__name__)


@dataclass
class ZenohSettings:
    mode: str = "client"
    connect: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)
    config_file: str | None = None

    def to_config(self) -> zenoh.Config:
        conf = zenoh.Config.from_file(self.config_file) if self.config_file else zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        if self.connect:
            conf.insert_json5("connect/endpoints", json.dumps(self.connect))
        if self.listen:
            conf.insert_json5("listen/endpoints", json.dumps(self.listen))
        # Explicit endpoints only: multicast scouting is unreliable in containers and CI.
        conf.insert_json5("scouting/multicast/enabled", "false")
        return conf


def open_session(settings: ZenohSettings) -> zenoh.Session:
    return zenoh.open(settings.to_config())


def encode(message: BaseModel) -> bytes:
    return message.model_dump_json(exclude_none=True).encode()


class Bus:
    """Publishes table topics with their declared encoding; remembers one publisher per key."""

    def __init__(self, session: zenoh.Session, site_id: str):
        self.session = session
        self.site_id = site_id
        self._publishers: dict[str, zenoh.Publisher] = {}
        self.published: dict[str, int] = {}

    def key(self, topic_name: str, **fields: Any) -> str:
        return topic(topic_name).key(site=self.site_id, **fields)

    def put(self, topic_name: str, message: BaseModel, **fields: Any) -> None:
        entry = topic(topic_name)
        if not isinstance(message, entry.model):
            raise TypeError(f"{topic_name} carries {entry.model.__name__}, not {type(message).__name__}")
        key = entry.key(site=self.site_id, **fields)
        publisher = self._publishers.get(key)
        if publisher is None:
            # Within the host a publication waits rather than being lost; the router drops it on a
            # congested link to another host where the topic table says so (rfidnav/router.py).
            publisher = self.session.declare_publisher(
                key,
                encoding=zenoh.Encoding(entry.encoding),
                congestion_control=zenoh.CongestionControl.BLOCK,
                priority=getattr(zenoh.Priority, entry.priority.upper()),
            )
            self._publishers[key] = publisher
        publisher.put(encode(message))
        self.published[topic_name] = self.published.get(topic_name, 0) + 1

    def close(self) -> None:
        for publisher in self._publishers.values():
            try:
                publisher.undeclare()
            except zenoh.ZError:  # session already closing
                pass
        self._publishers.clear()


@dataclass(frozen=True)
class Received:
    topic: Topic
    key: str
    payload: bytes


class Inbox:
    """Subscriptions feed one bounded queue; zenoh callbacks only enqueue, never block or compute."""

    def __init__(self, session: zenoh.Session, capacity: int = 200_000):
        self.session = session
        self.queue: queue.Queue[Received] = queue.Queue(maxsize=capacity)
        self.dropped = 0
        self._subscribers: list[zenoh.Subscriber] = []

    def subscribe(self, entry: Topic, selector: str) -> zenoh.Subscriber:
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                self.queue.put_nowait(Received(entry, str(sample.key_expr), sample.payload.to_bytes()))
            except queue.Full:
                self.dropped += 1

        subscriber = self.session.declare_subscriber(selector, on_sample)
        self._subscribers.append(subscriber)
        return subscriber

    def unsubscribe(self, subscriber: zenoh.Subscriber) -> None:
        if subscriber in self._subscribers:
            self._subscribers.remove(subscriber)
        try:
            subscriber.undeclare()
        except zenoh.ZError:
            pass

    def close(self) -> None:
        for sub in self._subscribers:
            try:
                sub.undeclare()
            except zenoh.ZError:
                pass
        self._subscribers.clear()
