"""A vehicle's MAVLink 2 links: UDP (`Endpoint`) and a TCP listener (`TcpLink`), both non-blocking,
with pymavlink's encoder/parser per link (sequence numbers and signing streams are per link, as on
the real autopilots).

Every outgoing frame goes through `write` (pymavlink calls it as its `file`). `Endpoint` sends it
to the configured target and, like PX4, to every peer it has heard a valid message from. Incoming
datagrams are parsed one at a time; whatever a datagram leaves unparsed is dropped (UDP never
splits a frame across datagrams), so garbage cannot eat the next frame. `TcpLink` is a byte
stream: a frame split across reads is completed by the next read. Bad frames are counted, never
raised.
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
TCP_READ_BYTES = 65536       # per read; at most TCP_READS_PER_POLL reads per poll, the rest waits
TCP_READS_PER_POLL = 4
TCP_MAX_PENDING = 256 * 1024  # bytes queued for a slow TCP client before whole frames are dropped
# MAVLink signing timestamps count 10 us units since 2015-01-01 00:00 UTC.
_SIGNING_EPOCH = 1420070400


def _signing_now() -> int:
    return int((time.time() - _SIGNING_EPOCH) * 1e5)


@dataclass
class LinkCounters:
    """Per-link statistics (mutable; read them from the server object)."""
    rx_datagrams: int = 0        # UDP datagrams; TCP reads
    rx_ok: int = 0
    rx_bad: int = 0              # bad CRC, bad prefix, bad length, truncated
    rx_unknown: int = 0          # message ids this dialect does not know
    rx_rejected_signing: int = 0  # unsigned or wrongly signed while a key is set
    tx: int = 0
    tx_errors: int = 0           # send failures, frames dropped for a slow TCP client


class Link:
    """What every link kind shares: the encoder/parser, signing, counting what comes in."""
    connected = True             # a UDP link always has its target; a TCP link only with a client

    def __init__(self, sysid: int, signing_key: bytes | None, link_id: int, compid: int):
        self.sysid = sysid
        self.counters = LinkCounters()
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

    def _parse(self, data: bytes) -> list:
        """The good messages in `data`, counting the rest (the parser keeps a partial frame)."""
        c = self.counters
        c.rx_datagrams += 1
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception:
            msgs = []
            c.rx_bad += 1
        out = []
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
                out.append(m)
        return out

    def _reset_parser(self) -> None:
        m = self.mav
        m.buf = bytearray()
        m.buf_index = 0
        m.expected_length = mav.HEADER_LEN_V1 + 2
        m.have_prefix_error = False


class Endpoint(Link):
    """A UDP link: listens on `listen`, sends to `target` and to the peers it heard from."""

    def __init__(self, sysid: int, listen: tuple[str, int], target: tuple[str, int],
                 signing_key: bytes | None = None, link_id: int = 0, compid: int = 1):
        self.target = target
        self.peers: list[tuple[str, int]] = [target]
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind(listen)
        except OSError as e:
            sock.close()
            raise OSError(f"cannot listen on {listen[0]}:{listen[1]} for sysid {sysid}: {e.strerror}") from None
        sock.setblocking(False)
        self.sock = sock
        super().__init__(sysid, signing_key, link_id, compid)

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

    def receive(self, max_datagrams: int = 64) -> list:
        """Decoded good messages from up to max_datagrams pending datagrams (the rest wait)."""
        out = []
        for _ in range(max_datagrams):
            try:
                data, addr = self.sock.recvfrom(4096)
            except BlockingIOError:
                break
            except OSError:    # ICMP port-unreachable from a peer that went away
                continue
            msgs = self._parse(data)
            if self.mav.buf_len() > 0:
                self.counters.rx_bad += 1   # truncated frame at the end of the datagram
            self._reset_parser()
            out += msgs
            if msgs and addr not in self.peers:
                if len(self.peers) >= MAX_PEERS:
                    del self.peers[1]   # keep the configured target, drop the oldest heard peer
                self.peers.append(addr)
        return out

    def close(self) -> None:
        self.sock.close()


class TcpLink(Link):
    """A TCP listener serving one client at a time, like ArduPilot SITL's SERIAL0 (tcp:5760).

    `sock` is what to wait on: the listener while nobody is connected, else the client. A second
    client waits in the listen backlog until the first is gone, as on ArduPilot, whose serial
    port has one peer. The vehicle never waits for a client (ArduPilot SITL does only with
    --wait). A disconnect just closes this link; the parser starts afresh for the next client."""
    connected = False

    def __init__(self, sysid: int, listen: tuple[str, int], signing_key: bytes | None = None,
                 link_id: int = 0, compid: int = 1):
        lsock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        # a restarted vehicle can listen again while the last client's connection is in TIME_WAIT
        lsock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            lsock.bind(listen)
            lsock.listen(4)
        except OSError as e:
            lsock.close()
            raise OSError(f"cannot listen on tcp {listen[0]}:{listen[1]} for sysid {sysid}: {e.strerror}") from None
        lsock.setblocking(False)
        self.listener = lsock
        self.client: socket.socket | None = None
        self._pending = bytearray()
        super().__init__(sysid, signing_key, link_id, compid)

    @property
    def sock(self) -> socket.socket:
        return self.client if self.client is not None else self.listener

    def receive(self) -> list:
        """Accept a waiting client, or read what the client sent (closing the link at its end)."""
        if self.client is None:
            try:
                client, _ = self.listener.accept()
            except OSError:      # it gave up before we accepted
                return []
            client.setblocking(False)
            client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.client, self.connected = client, True
            return []
        out = []
        for _ in range(TCP_READS_PER_POLL):
            try:
                data = self.client.recv(TCP_READ_BYTES)
            except BlockingIOError:
                break
            except OSError:
                data = b""
            if not data:
                self._drop_client()
                break
            out += self._parse(data)
        return out

    def write(self, buf: bytes) -> None:
        """pymavlink's output hook. Nothing without a client. A client that reads slower than the
        vehicle sends gets whole frames dropped past TCP_MAX_PENDING bytes (counted), so the
        stream stays framed and the vehicle never blocks."""
        if self.client is None:
            return
        self._pending += buf
        if not self._send_pending():
            return
        if len(self._pending) > TCP_MAX_PENDING:
            # the backlog is far longer than one frame, so none of this frame went: drop it whole
            del self._pending[-len(buf):]
            self.counters.tx_errors += 1
            return
        self.counters.tx += 1

    def _send_pending(self) -> bool:
        """Send what the socket takes; False when the client is gone. The link is closed by
        receive(), which the server calls for the socket's end of file: the server then waits on
        the listener again."""
        try:
            sent = self.client.send(self._pending)
        except BlockingIOError:
            return True
        except OSError:
            self._pending.clear()
            self.counters.tx_errors += 1
            return False
        del self._pending[:sent]
        return True

    def _drop_client(self) -> None:
        self.client.close()
        self.client, self.connected = None, False
        self._pending.clear()
        self._reset_parser()

    def close(self) -> None:
        if self.client is not None:
            self._drop_client()
        self.listener.close()
