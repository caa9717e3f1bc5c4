"""Telemetry logs in the QGroundControl / MAVProxy ``.tlog`` format.

Each record is an 8-byte big-endian unsigned integer (microseconds since the Unix epoch,
wall clock at the moment the frame was sent or received) followed by the raw MAVLink frame
bytes (v1 or v2, signature included when signed). There is no header and no framing beyond
the MAVLink frame itself, which is what pymavlink's ``mavutil.mavlink_connection(path)`` and
``mavlogdump.py`` expect.

Which vehicle and which direction a record belongs to is carried by the frame itself:
- incoming frames (vehicle -> us) carry the vehicle's system id as the source system;
- outgoing frames (us -> vehicle) carry our ground-station system id (``GCS_SYSID`` = 255,
  component ``GCS_COMPID`` = 190, MAV_COMP_ID_MISSIONPLANNER, as QGroundControl does) as the
  source, and the vehicle in their ``target_system`` field (0 = broadcast).
``direction_of(msg)`` and ``vehicle_of(msg)`` decode that.

The writer flushes every record so a crash loses at most the record being written; the reader
stops cleanly at a truncated last record and skips garbage between records.
"""
from __future__ import annotations

import os
import struct
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass

from pymavlink import mavutil

GCS_SYSID = 255
GCS_COMPID = 190

_STAMP = struct.Struct(">Q")


class TlogWriter:
    """Thread-safe append-only tlog writer (several links may share one file)."""

    def __init__(self, path: str | os.PathLike, append: bool = False):
        self.path = os.fspath(path)
        # Unbuffered: every record reaches the OS as one write, so a killed process
        # leaves at most a truncated last record.
        self._f = open(self.path, "ab" if append else "wb", buffering=0)
        self._lock = threading.Lock()
        self.records = 0

    def write(self, frame: bytes, t_wall: float | None = None) -> None:
        """Append one raw MAVLink frame stamped with ``t_wall`` (s since epoch; default now)."""
        if not frame:
            return
        usec = int((time.time() if t_wall is None else t_wall) * 1e6)
        with self._lock:
            if self._f.closed:
                return
            self._f.write(_STAMP.pack(usec) + bytes(frame))
            self.records += 1

    def close(self) -> None:
        with self._lock:
            if not self._f.closed:
                self._f.close()

    def __enter__(self) -> "TlogWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass(frozen=True)
class TlogRecord:
    t: float          # s since epoch (the record's stamp)
    msg: object       # pymavlink message


def read_tlog(path: str | os.PathLike, types: set[str] | None = None,
              keep_bad_data: bool = False) -> Iterator[TlogRecord]:
    """Yield the records of a tlog in file order through pymavlink's own log reader.

    A truncated last record ends the iteration; garbage between records shows up as pymavlink
    BAD_DATA, which is skipped unless ``keep_bad_data``.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"tlog {path!r} does not exist")
    conn = mavutil.mavlink_connection(path, robust_parsing=True)
    try:
        while True:
            try:
                msg = conn.recv_msg()
            except (struct.error, ValueError, IndexError):
                # pymavlink may raise on a record cut inside its header: treat as end of log.
                return
            if msg is None:
                return
            mtype = msg.get_type()
            if mtype == "BAD_DATA" and not keep_bad_data:
                continue
            if types is not None and mtype not in types:
                continue
            yield TlogRecord(t=float(getattr(msg, "_timestamp", 0.0)), msg=msg)
    finally:
        conn.close()


def direction_of(msg) -> str:
    """'out' for frames we sent (source = our GCS id), 'in' for frames from vehicles."""
    return "out" if msg.get_srcSystem() == GCS_SYSID else "in"


def vehicle_of(msg) -> int:
    """System id of the vehicle a frame belongs to (0 = an outgoing broadcast)."""
    if direction_of(msg) == "in":
        return msg.get_srcSystem()
    return int(getattr(msg, "target_system", 0))
