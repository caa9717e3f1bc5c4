import socket
import struct
import threading
import time

import pytest

from bridge.fault_proxy import FaultProxy, Impairment, Route


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _sockets():
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    return gcs, vehicle


def _drain(sock, timeout=0.5):
    """All datagrams until the socket is quiet for `timeout`, with arrival times."""
    sock.settimeout(timeout)
    out = []
    while True:
        try:
            data, addr = sock.recvfrom(65535)
        except socket.timeout:
            return out
        out.append((time.monotonic(), data, addr))


class _Collector(threading.Thread):
    """Reads while the test sends, so the kernel's receive buffer never overflows."""

    def __init__(self, sock, timeout=0.5):
        super().__init__(daemon=True)
        self.sock, self.timeout, self.got = sock, timeout, []
        self.start()

    def run(self):
        self.got = _drain(self.sock, self.timeout)

    def result(self):
        self.join()
        return self.got


def test_loss_latency_and_return_path():
    gcs, vehicle = _sockets()
    port = _free_udp_port()
    imp = Impairment(loss=0.2, latency_s=0.05, jitter_s=0.02)
    with FaultProxy([Route(port, gcs.getsockname())], uplink=imp, seed=1) as proxy:
        sent_at = {}
        collector = _Collector(gcs)
        for k in range(500):
            sent_at[k] = time.monotonic()
            vehicle.sendto(struct.pack("<I", k), ("127.0.0.1", port))
            time.sleep(0.0005)
        got = collector.result()
        seqs = [struct.unpack("<I", d)[0] for _, d, _ in got]
        delays = [t - sent_at[s] for (t, _, _), s in zip(got, seqs)]
        # 20 % loss: 400 expected; binomial sd ~ 9
        assert 350 <= len(seqs) <= 450
        assert min(delays) >= 0.03 - 0.002          # latency - jitter
        assert sorted(delays)[len(delays) // 2] == pytest.approx(0.05, abs=0.015)
        # the ground station answers the address it heard from; the proxy takes it back to the vehicle
        reply_addr = got[0][2]
        collector = _Collector(vehicle)
        for k in range(200):
            gcs.sendto(b"ack%d" % k, reply_addr)
        back = collector.result()
        assert 140 <= len(back) <= 190
        st = proxy.stats()[0]
        assert st["to_gcs"]["received"] == 500 and st["to_gcs"]["dropped"] == 500 - len(seqs)


def test_duplicate_and_reorder():
    gcs, vehicle = _sockets()
    port = _free_udp_port()
    imp = Impairment(duplicate=0.3, reorder=0.3, reorder_delay_s=0.03)
    with FaultProxy([Route(port, gcs.getsockname())], uplink=imp, seed=2):
        collector = _Collector(gcs)
        for k in range(200):
            vehicle.sendto(struct.pack("<I", k), ("127.0.0.1", port))
            time.sleep(0.001)
        seqs = [struct.unpack("<I", d)[0] for _, d, _ in collector.result()]
        assert len(seqs) > len(set(seqs))                      # duplicates arrived
        assert any(b < a for a, b in zip(seqs, seqs[1:]))      # and out of order
        assert set(seqs) == set(range(200))                    # but nothing was lost


def test_outages_drop_everything_then_recover():
    gcs, vehicle = _sockets()
    port = _free_udp_port()
    with FaultProxy([Route(port, gcs.getsockname())], uplink=Impairment(outages=((0.0, 0.3),))) as proxy:
        vehicle.sendto(b"during-scheduled", ("127.0.0.1", port))
        assert _drain(gcs, 0.1) == []
        time.sleep(0.3)
        vehicle.sendto(b"after", ("127.0.0.1", port))
        assert [d for _, d, _ in _drain(gcs, 0.2)] == [b"after"]
        proxy.outage(0.3)
        vehicle.sendto(b"during-forced", ("127.0.0.1", port))
        assert _drain(gcs, 0.1) == []


def test_time_scale_divides_delay():
    gcs, vehicle = _sockets()
    port = _free_udp_port()
    with FaultProxy([Route(port, gcs.getsockname())], uplink=Impairment(latency_s=0.2), time_scale=4.0):
        t = time.monotonic()
        vehicle.sendto(b"x", ("127.0.0.1", port))
        (arrived, _, _), = _drain(gcs, 0.3)
        assert 0.045 <= arrived - t <= 0.12                   # 0.2 s of sim time at speedup 4


def test_bad_impairment_is_named():
    with pytest.raises(ValueError, match="loss"):
        Impairment(loss=1.5)
