"""The errors every vehicle link raises (both transports, the fleet, the strategies)."""
from __future__ import annotations


class LinkError(RuntimeError):
    """Base of every error raised by a vehicle link."""


class CommandError(LinkError):
    """A command (or parameter/mode request) failed; names the vehicle, command and result."""

    def __init__(self, sysid: int, command: str, result: str, detail: str = ""):
        self.sysid, self.command, self.result, self.detail = sysid, command, result, detail
        msg = f"vehicle {sysid}: {command} failed: {result}"
        super().__init__(msg + (f" ({detail})" if detail else ""))


class LinkTimeout(LinkError):
    """A state the caller waited for was not reached in time."""
