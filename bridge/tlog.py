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
    end: int = 0      # file offset just past this record: where a reader of a growing log goes on


def read_tlog(path: str | os.PathLike, types: set[str] | None = None,
              keep_bad_data: bool = False, start: int = 0) -> Iterator[TlogRecord]:
    """Yield the records of a tlog in file order, from byte `start` (0, or a record's `end` from
    an earlier read of a log that is still being written).

    Records are split by their MAVLink headers and only the frames of the asked ``types`` are
    decoded (pymavlink's decoder, CRC checked): a flight's tlog of 24 000 frames took 2.9 s of
    CPU through pymavlink's byte-at-a-time log reader, for any ``types``. From the first record
    that does not frame (garbage, a bad CRC) on, pymavlink's own reader takes over, as robust
    as before: a truncated last record ends the iteration; garbage between records shows up as
    pymavlink BAD_DATA, which is skipped unless ``keep_bad_data``.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"tlog {path!r} does not exist")
    with open(path, "rb") as f:
        f.seek(start)
        data = f.read()
    dialect = _dialect()
    ids = {cls.msgname: msgid for msgid, cls in dialect.mavlink_map.items()}
    wanted = None if types is None else {ids[t] for t in types if t in ids}
    decoder = dialect.MAVLink(None)
    off, end = 0, len(data)
    while off < end:
        frame_len = _frame_length(data, off + 8)
        if frame_len is None:
            break
        if off + 8 + frame_len > end:
            return      # the last record, cut by a crash
        msgid = (data[off + 15] | data[off + 16] << 8 | data[off + 17] << 16) if data[off + 8] == _MAGIC_V2 \
            else data[off + 13]
        if wanted is None or msgid in wanted:
            try:
                msg = decoder.decode(bytearray(data[off + 8:off + 8 + frame_len]))
            except Exception:   # pymavlink raises MAVError, struct.error, ... on a bad frame
                break
            t = _STAMP.unpack_from(data, off)[0] * 1e-6
            msg._timestamp = t
            yield TlogRecord(t=t, msg=msg, end=start + off + 8 + frame_len)
        off += 8 + frame_len
    if off < end:
        yield from _read_with_pymavlink(path, start + off, types, keep_bad_data)


_MAGIC_V1, _MAGIC_V2 = 0xFE, 0xFD
_IFLAG_SIGNED = 0x01


def _dialect():
    """MAVLink 2 with every message pymavlink knows (ArduPilot's own ones too, as a tlog of a real
    ArduCopter has them); imported on first read: writers and vehicles do not need it."""
    from pymavlink.dialects.v20 import all as dialect
    return dialect


def _frame_length(data: bytes, at: int) -> int | None:
    """Bytes of the MAVLink frame starting at `at` (None: no frame starts there; a frame cut
    short by the end of the data still gets its full length)."""
    if at + 10 > len(data):
        return None if at >= len(data) else (len(data) - at + 1)   # a cut header: reported as cut
    if data[at] == _MAGIC_V2:
        return 12 + data[at + 1] + (13 if data[at + 2] & _IFLAG_SIGNED else 0)
    if data[at] == _MAGIC_V1:
        return 8 + data[at + 1]
    return None


def _read_with_pymavlink(path: str, offset: int, types: set[str] | None,
                         keep_bad_data: bool) -> Iterator[TlogRecord]:
    """pymavlink's log reader from byte `offset` (a record boundary) to the end."""
    conn = mavutil.mavlink_connection(path, robust_parsing=True)
    try:
        conn.f.seek(offset)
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
            yield TlogRecord(t=float(getattr(msg, "_timestamp", 0.0)), msg=msg, end=conn.f.tell())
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
