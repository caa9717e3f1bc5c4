"""One vehicle's MAVLink 2 link: a non-blocking UDP socket plus pymavlink's encoder/parser.

Every outgoing frame goes through `Endpoint.write` (pymavlink calls it as its `file`), which
sends it to the configured target and, like PX4, to every peer it has heard a valid message
from. Incoming datagrams are parsed one at a time; whatever a datagram leaves unparsed is
dropped (UDP never splits a frame across datagrams), so garbage cannot eat the next frame.
Bad frames are counted, never raised.
"""
from __future__ import annotations

import hashlib
import hmac
import socket
import struct
import time
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mav

MAX_PEERS = 8
# MAVLink signing timestamps count 10 us units since 2015-01-01 00:00 UTC.
_SIGNING_EPOCH = 1420070400


def _signing_now() -> int:
    return int((time.time() - _SIGNING_EPOCH) * 1e5)


@dataclass
class LinkCounters:
    """Per-vehicle link statistics (mutable; read them from the server object)."""
    rx_datagrams: int = 0
    rx_ok: int = 0
    rx_bad: int = 0              # bad CRC, bad prefix, bad length, truncated
    rx_unknown: int = 0          # message ids this dialect does not know
    rx_rejected_signing: int = 0  # unsigned or wrongly signed while a key is set
    tx: int = 0
    tx_errors: int = 0


class Endpoint:
    def __init__(self, sysid: int, listen: tuple[str, int], target: tuple[str, int],
                 signing_key: bytes | None = None, link_id: int = 0, compid: int = 1):
        self.sysid = sysid
        self.target = target
        self.peers: list[tuple[str, int]] = [target]
        self.counters = LinkCounters()
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind(listen)
        except OSError as e:
            sock.close()
            raise OSError(f"cannot listen on {listen[0]}:{listen[1]} for sysid {sysid}: {e.strerror}") from None
        sock.setblocking(False)
        self.sock = sock
        self.mav = mav.MAVLink(self, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        if signing_key is not None:
            s = self.mav.signing
            s.secret_key = signing_key
            s.link_id = link_id
            s.sign_outgoing = True
            s.timestamp = _signing_now()
            s.allow_unsigned_callback = lambda _mav, _msgid: False
            self.mav.check_signature = self._check_signature

    def _check_signature(self, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        """pymavlink's check with the order fixed: the signature is verified before the stream
        timestamp is advanced, so a forged frame with a future timestamp cannot lock out the
        real sender (replay protection per link id / system / component as the spec says)."""
        s = self.mav.signing
        digest = hashlib.sha256(s.secret_key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(digest, bytes(msgbuf[-6:])):
            return False
        tlow, thigh = struct.unpack("<IH", msgbuf[-12:-6])
        timestamp = tlow + (thigh << 32)
        stream = (msgbuf[-13], src_system, src_component)
        last = s.stream_timestamps.get(stream)
        if (last is not None and timestamp <= last) or (last is None and timestamp + 6_000_000 < s.timestamp):
            return False     # replayed, or a new stream more than a minute old
        s.stream_timestamps[stream] = timestamp
        s.timestamp = max(s.timestamp, timestamp)
        return True

    def fileno(self) -> int:
        return self.sock.fileno()

    def write(self, buf: bytes) -> None:
        """pymavlink's output hook: the one place frames leave the vehicle."""
        for addr in self.peers:
            try:
                self.sock.sendto(buf, addr)
                self.counters.tx += 1
            except OSError:
                self.counters.tx_errors += 1

    def send(self, msg) -> None:
        s = self.mav.signing
        if s.sign_outgoing:
            # The timestamp follows the clock, as ArduPilot's (GPS time / RTC): pymavlink only adds
            # one per frame, so after minutes a vehicle's frames fell more than a minute behind
            # the clock, and a ground station joining then rejected them as a stale stream.
            s.timestamp = max(s.timestamp, _signing_now())
        try:
            self.mav.send(msg)
        except Exception:   # a value that does not pack must not stop the vehicle
            self.counters.tx_errors += 1

    def receive(self, max_datagrams: int = 64) -> list:
        """Decoded good messages from up to max_datagrams pending datagrams (the rest wait)."""
        out = []
        c = self.counters
        for _ in range(max_datagrams):
            try:
                data, addr = self.sock.recvfrom(4096)
            except BlockingIOError:
                break
            except OSError:    # ICMP port-unreachable from a peer that went away
                continue
            c.rx_datagrams += 1
            good = 0
            try:
                msgs = self.mav.parse_buffer(data) or []
            except Exception:
                msgs = []
                c.rx_bad += 1
            if self.mav.buf_len() > 0:
                c.rx_bad += 1   # truncated frame at the end of the datagram
            self._reset_parser()
            for m in msgs:
                kind = m.get_type()
                if kind == "BAD_DATA":
                    if "signature" in m.reason:
                        c.rx_rejected_signing += 1
                    else:
                        c.rx_bad += 1
                elif kind.startswith("UNKNOWN"):
                    c.rx_unknown += 1
                else:
                    c.rx_ok += 1
                    good += 1
                    out.append(m)
            if good and addr not in self.peers:
                if len(self.peers) >= MAX_PEERS:
                    del self.peers[1]   # keep the configured target, drop the oldest heard peer
                self.peers.append(addr)
        return out

    def _reset_parser(self) -> None:
        m = self.mav
        m.buf = bytearray()
        m.buf_index = 0
        m.expected_length = mav.HEADER_LEN_V1 + 2
        m.have_prefix_error = False

    def close(self) -> None:
        self.sock.close()
