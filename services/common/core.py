"""What every service core shares: outputs as data, rejections as counted records, no I/O."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any

from pydantic import BaseModel


@dataclass(frozen=True)
class Output:
    """A message a core wants published: the topic-table name, its key fields, the message."""

    topic: str
    fields: dict[str, Any]
    message: BaseModel


@dataclass(frozen=True)
class Rejection:
    reason: str
    detail: str


@dataclass
class CoreBase:
    """Bad input never escapes a core as an exception: it becomes a counted rejection with a reason."""

    rejected: Counter[str] = field(default_factory=Counter, init=False)
    _pending_rejections: list[Rejection] = field(default_factory=list, init=False, repr=False)

    def reject(self, reason: str, detail: str = "") -> list[Output]:
        self.rejected[reason] += 1
        if len(self._pending_rejections) < 1000:
            self._pending_rejections.append(Rejection(reason, detail))
        return []

    def drain_rejections(self) -> list[Rejection]:
        pending, self._pending_rejections = self._pending_rejections, []
        return pending

    def diagnostics(self) -> dict[str, float | int | str]:
        return {}

    def wanted(self, topic: str) -> set[str]:
        """For an input taken on demand (one subscription per vehicle, see ``on_demand_inputs`` in
        the registry): the vehicle ids whose messages this core wants now."""
        return set()

    def handle(self, topic: str, fields: dict[str, str], message: BaseModel) -> list[Output]:  # pragma: no cover
        raise NotImplementedError
