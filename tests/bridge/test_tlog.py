"""The tlog writer/reader against pymavlink's own log reader."""
import os
import struct
import subprocess
import sys

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from bridge.tlog import GCS_COMPID, GCS_SYSID, TlogWriter, direction_of, read_tlog, vehicle_of


def _frame(sysid, msg_fn, seq=0):
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1 if sysid != GCS_SYSID else GCS_COMPID)
    mav.seq = seq
    return msg_fn(mav).pack(mav)


def _session(path, n=20, t0=1_700_000_000.0):
    """n heartbeats from vehicle 2 interleaved with n COMMAND_LONGs from us to vehicle 2."""
    with TlogWriter(path) as w:
        for i in range(n):
            w.write(_frame(2, lambda m: m.heartbeat_encode(6, 12, 0, 0, 4), seq=i), t0 + 0.1 * i)
            w.write(_frame(GCS_SYSID, lambda m: m.command_long_encode(2, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0), seq=i),
                    t0 + 0.1 * i + 0.05)
    return t0


def test_round_trip_through_pymavlink_reader(tmp_path):
    path = tmp_path / "s.tlog"
    t0 = _session(path)
    # pymavlink's own reader, not ours
    conn = mavutil.mavlink_connection(str(path))
    got = []
    while (m := conn.recv_msg()) is not None:
        got.append((m.get_type(), m._timestamp))
    assert len(got) == 40
    assert got[0] == ("HEARTBEAT", pytest.approx(t0, abs=1e-5))
    assert got[1][0] == "COMMAND_LONG"
    assert got[-1][1] == pytest.approx(t0 + 1.95, abs=1e-5)


def test_reader_direction_and_vehicle(tmp_path):
    path = tmp_path / "s.tlog"
    t0 = _session(path, n=3)
    recs = list(read_tlog(path))
    assert [r.msg.get_type() for r in recs] == ["HEARTBEAT", "COMMAND_LONG"] * 3
    assert [direction_of(r.msg) for r in recs[:2]] == ["in", "out"]
    assert [vehicle_of(r.msg) for r in recs[:2]] == [2, 2]
    assert recs[1].t == pytest.approx(t0 + 0.05, abs=1e-5)
    assert [r.msg.get_type() for r in read_tlog(path, types={"COMMAND_LONG"})] == ["COMMAND_LONG"] * 3


@pytest.mark.parametrize("cut", [1, 5, 8, 12, 20])
def test_truncated_last_record_replays_up_to_last_complete(tmp_path, cut):
    path = tmp_path / "s.tlog"
    _session(path, n=5)
    data = path.read_bytes()
    last_len = 8 + len(_frame(GCS_SYSID, lambda m: m.command_long_encode(2, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)))
    path.write_bytes(data[: len(data) - last_len + cut])  # crash after `cut` bytes of the last record
    recs = list(read_tlog(path))
    assert len(recs) == 9
    assert recs[-1].msg.get_type() == "HEARTBEAT"


def test_garbage_in_the_middle_is_skipped(tmp_path):
    path = tmp_path / "s.tlog"
    _session(path, n=4)
    data = bytearray(path.read_bytes())
    hb_len = 8 + len(_frame(2, lambda m: m.heartbeat_encode(6, 12, 0, 0, 4)))
    cl_len = 8 + len(_frame(GCS_SYSID, lambda m: m.command_long_encode(2, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)))
    cut = 2 * (hb_len + cl_len)  # junk between the 4th and 5th record
    junk = struct.pack(">Q", 1_700_000_000_000_000) + os.urandom(37).replace(b"\xfd", b"\x00").replace(b"\xfe", b"\x00")
    path.write_bytes(bytes(data[:cut]) + junk + bytes(data[cut:]))
    types = [r.msg.get_type() for r in read_tlog(path)]
    # every valid frame after the junk is recovered
    assert types.count("HEARTBEAT") == 4
    assert types.count("COMMAND_LONG") == 4
    assert any(r.msg.get_type() == "BAD_DATA" for r in read_tlog(path, keep_bad_data=True))


def test_mavlogdump_reads_it(tmp_path):
    path = tmp_path / "s.tlog"
    _session(path, n=2)
    dump = os.path.join(os.path.dirname(sys.executable), "mavlogdump.py")
    if not os.path.exists(dump):
        pytest.skip("mavlogdump.py not installed next to the interpreter")
    out = subprocess.run([sys.executable, dump, "--types", "HEARTBEAT", str(path)],
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    assert out.stdout.count("HEARTBEAT") == 2


def test_missing_file_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.tlog"):
        list(read_tlog(tmp_path / "nope.tlog"))


def test_reader_matches_pymavlink_for_v1_signed_and_ardupilot_frames(tmp_path):
    """Our reader splits records by their MAVLink headers; pymavlink's reads byte by byte: the same
    records, stamps and fields for MAVLink 1, signed MAVLink 2 and ArduPilot-dialect frames."""
    from pymavlink.dialects.v20 import all as dialect
    path = tmp_path / "mixed.tlog"
    signed = dialect.MAVLink(None, srcSystem=3, srcComponent=1)
    signed.signing.secret_key, signed.signing.sign_outgoing, signed.signing.link_id = os.urandom(32), True, 1
    signed.signing.timestamp = 1234567
    plain = dialect.MAVLink(None, srcSystem=2, srcComponent=1)
    frames = [plain.heartbeat_encode(2, 3, 0, 0, 4).pack(plain, force_mavlink1=True),
              plain.attitude_encode(1000, 0.1, -0.2, 0.3, 0, 0, 0).pack(plain),
              signed.local_position_ned_encode(1010, 1.0, 2.0, -3.0, 0.1, 0.2, 0.3).pack(signed),
              plain.simstate_encode(0.1, 0.2, 0.3, 0, 0, 0, 0, 0, 0, 473977420, 85455940).pack(plain),
              plain.ahrs2_encode(0.1, 0.2, 0.3, 10.0, 473977420, 85455940).pack(plain)]
    with TlogWriter(path) as w:
        for k, frame in enumerate(frames * 3):
            w.write(frame, 1_700_000_000.0 + 0.01 * k)
    ours = list(read_tlog(path))
    # pymavlink's dialect is process-wide and whoever connected last chose it (tests/simproc's
    # clients choose "common", which has no SIMSTATE): ask for ours, put theirs back
    previous = mavutil.current_dialect
    try:
        conn = mavutil.mavlink_connection(str(path), dialect="all")
        theirs = []
        while (m := conn.recv_msg()) is not None:
            theirs.append(m)
    finally:
        mavutil.set_dialect(previous)
    assert len(ours) == len(theirs) == 15
    for a, b in zip(ours, theirs):
        assert (a.msg.get_type(), a.msg.get_srcSystem(), a.t) == (b.get_type(), b.get_srcSystem(), b._timestamp)
        assert str(a.msg.to_dict()) == str(b.to_dict())
    assert [r.msg.get_type() for r in read_tlog(path, types={"AHRS2"})] == ["AHRS2"] * 3
