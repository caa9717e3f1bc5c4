"""A vehicle's STATUSTEXT messages, reassembled from their chunks.

MAVLink 2 STATUSTEXT carries at most 50 characters; a longer text goes out as several frames with
the same non-zero ``id`` and ``chunk_seq`` 0, 1, ...; a chunk with a NUL in it (shorter than 50
once decoded) is the last. ``id`` 0 is a text complete in one frame. PX4 and ArduPilot both chunk
their pre-arm reasons, so printing frames as they come shows fragments ('t\\t').
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

CHUNK_LEN = 50
# A chunked text whose last chunk never came (lost on the link) is emitted as it stands this
# long (wall seconds) after its first chunk, or when the vehicle starts another chunked text.
PARTIAL_TIMEOUT_S = 1.0


@dataclass(frozen=True)
class StatusText:
    t_wall: float       # time.monotonic() of its first chunk
    severity: int       # MAV_SEVERITY: 0 emergency .. 7 debug
    text: str


def _decoded(text) -> str:
    s = text if isinstance(text, str) else bytes(text).decode(errors="replace")
    return s.split("\x00", 1)[0]


class StatusTexts:
    """The latest complete texts (oldest first); feed every STATUSTEXT frame to ``add``."""

    def __init__(self, maxlen: int = 32):
        self._done: deque[StatusText] = deque(maxlen=maxlen)
        self._partial: dict[int, tuple[float, int, dict[int, str]]] = {}

    def add(self, now: float, severity: int, text, text_id: int = 0, chunk_seq: int = 0) -> None:
        piece = _decoded(text)
        self._expire(now, keep=text_id)
        if not text_id:
            self._done.append(StatusText(now, int(severity), piece))
            return
        t0, sev, chunks = self._partial.setdefault(text_id, (now, int(severity), {}))
        chunks[int(chunk_seq)] = piece
        if len(piece) < CHUNK_LEN:   # the NUL-terminated chunk: the text is complete
            del self._partial[text_id]
            self._done.append(StatusText(t0, sev, "".join(chunks[k] for k in sorted(chunks))))

    def _expire(self, now: float, keep: int) -> None:
        for tid in [k for k, (t0, _, _) in self._partial.items()
                    if k != keep and (keep or now - t0 > PARTIAL_TIMEOUT_S)]:
            t0, sev, chunks = self._partial.pop(tid)
            self._done.append(StatusText(t0, sev, "".join(chunks[k] for k in sorted(chunks))))

    def latest(self, since: float = -math.inf, max_severity: int = 7) -> StatusText | None:
        """The newest complete text from ``since`` on with severity <= max_severity (more urgent)."""
        for st in reversed(self._done):
            if st.t_wall < since:
                return None
            if st.severity <= max_severity:
                return st
        return None

    def __iter__(self):
        return iter(list(self._done))

    def __len__(self) -> int:
        return len(self._done)
