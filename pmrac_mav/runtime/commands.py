"""Vehicle commands with acknowledgement, retry and timeout, and the runtime's typed errors."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from ..link.autopilot import AckResult, Command, CommandAck


class CompanionError(RuntimeError):
    """Base class of the runtime's typed errors (one line, for the CLI: exit status 1)."""


class ConnectionTimeout(CompanionError):
    """No autopilot heartbeat within the connection timeout."""


class LinkLost(CompanionError):
    """The autopilot's heartbeat stopped (for ``heartbeat_timeout_s``)."""


class CommandFailed(CompanionError):
    """The autopilot refused a command."""

    def __init__(self, command: Command, result: AckResult):
        self.command, self.kind, self.result = command, command.kind, result
        super().__init__(f"autopilot refused {command.name}: {result.value}")


class CommandTimeout(CompanionError):
    """No acknowledgement after all tries."""

    def __init__(self, command: Command, tries: int, timeout_s: float):
        self.command, self.kind = command, command.kind
        super().__init__(f"no acknowledgement for {command.name} after {tries} tries of {timeout_s:g} s")


@dataclass
class Pending:
    command: Command
    sent_wall: float
    on_ok: Callable | None = None

    @property
    def tries(self) -> int:
        return self.command.attempt


class CommandSender:
    """One command in flight per family (``mode``, ``arm``, ``stream``: an autopilot acknowledges by
    command id), retried every ``timeout_s`` of wall time up to ``retries`` tries.

    ``send(item)`` hands a :class:`~pmrac_mav.link.autopilot.Command` to the link (the companion's
    outbox). :meth:`on_ack` returns ``(pending, result)`` for a final answer (None for an ack nobody
    waits for, or IN_PROGRESS, which restarts the timer); :meth:`poll` retries what is due and
    returns the commands that ran out of tries.
    """

    def __init__(self, send: Callable, *, timeout_s: float, retries: int, counters):
        self._send = send
        self.timeout_s = float(timeout_s)
        self.retries = int(retries)
        self.counters = counters
        self.pending: dict[str, Pending] = {}

    def send(self, command: Command, wall: float, on_ok: Callable | None = None) -> None:
        self.pending[command.family] = Pending(command, wall, on_ok)
        self._send(command)

    def busy(self, family: str) -> bool:
        return family in self.pending

    def on_ack(self, ack: CommandAck, wall: float):
        pend = self.pending.get(ack.family)
        if pend is None:
            self.counters["ack_unexpected"] += 1
            return None
        if ack.result is AckResult.IN_PROGRESS:
            pend.sent_wall = wall
            return None
        del self.pending[ack.family]
        return pend, ack.result

    def poll(self, wall: float) -> list[Pending]:
        expired = []
        for family, pend in list(self.pending.items()):
            if wall - pend.sent_wall < self.timeout_s:
                continue
            if pend.tries >= self.retries:
                del self.pending[family]
                expired.append(pend)
                continue
            pend.command = pend.command.retry()
            pend.sent_wall = wall
            self.counters["command_retries"] += 1
            self._send(pend.command)
        return expired
