"""`sim-vehicle`: run N simulated PX4/ArduPilot quadrotors on MAVLink 2 over UDP.

Example: sim-vehicle --count 3 --speedup 5
  vehicle i: sysid i+1, sends to 127.0.0.1:14540+i, listens on 127.0.0.1:14580+i (API link);
  GCS link: PX4 UDP from 127.0.0.1:18570+i to 127.0.0.1:14550, ArduPilot TCP on 127.0.0.1:5760+10i
"""
from __future__ import annotations

import argparse
import gc
import math
import os
import signal
import stat
import sys

from contracts.constants import AP_TCP_BASE, GCS_PORT, PX4_BASE_PORT, PX4_GCS_LOCAL_BASE, PX4_LISTEN_OFFSET, PX4_SITL_HOME
from sim_vehicle.endpoint import TcpLink
from sim_vehicle.models import MODELS
from sim_vehicle.personas import PERSONAS
from sim_vehicle.server import SimConfig, SimServer


class _Parser(argparse.ArgumentParser):
    def error(self, message):   # one line, naming the argument
        self.exit(2, f"sim-vehicle: error: {message}\n")


def _floats(n: int, what: str):
    def conv(text: str):
        parts = text.split(",")
        try:
            vals = tuple(float(p) for p in parts)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {what}") from None
        if len(vals) != n or not all(math.isfinite(v) for v in vals):
            raise argparse.ArgumentTypeError(f"{text!r} is not {what}")
        return vals
    return conv


def _int_range(lo: int, hi: int):
    def conv(text: str):
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"{v} not in {lo}..{hi}")
        return v
    return conv


def _speedup(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be > 0 (inf: as fast as possible)")
    return v


def _nonneg(hi: float):
    def conv(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not 0 <= v <= hi:
            raise argparse.ArgumentTypeError(f"{v:g} not in [0, {hi:g}]")
        return v
    return conv


def _key(text: str) -> bytes:
    t = text.strip()
    if len(t) != 64:
        raise argparse.ArgumentTypeError(f"must be 64 hex characters (32 bytes), got {len(t)}")
    try:
        return bytes.fromhex(t)
    except ValueError:
        raise argparse.ArgumentTypeError("is not hexadecimal") from None


def _key_file(path: str) -> bytes:
    """The secret from a file holding 64 hex characters (contents never echoed in errors)."""
    try:
        st = os.stat(path)
        if not stat.S_ISREG(st.st_mode) or st.st_size > 1024:
            raise argparse.ArgumentTypeError(f"{path!r} must be a regular file of at most 1 KiB")
        with open(path, encoding="ascii") as f:
            text = f.read().strip()
    except (OSError, UnicodeDecodeError) as e:
        reason = e.strerror if isinstance(e, OSError) and e.strerror else "not ASCII text"
        raise argparse.ArgumentTypeError(f"cannot read {path!r}: {reason}") from None
    if len(text) != 64 or any(c not in "0123456789abcdefABCDEF" for c in text):
        raise argparse.ArgumentTypeError(f"{path!r} must hold 64 hex characters (32 bytes); contents not shown")
    if st.st_mode & 0o077:
        print(f"sim-vehicle: warning: key file {path!r} is readable by other users (chmod 600)", file=sys.stderr)
    return bytes.fromhex(text)


def _param(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    try:
        if not sep:
            raise ValueError
        return name.strip().upper(), float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not NAME=VALUE") from None


def _rate(text: str) -> tuple[str, float]:
    name, _, hz = text.partition("=")
    try:
        return name.strip().upper(), float(hz)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not NAME=HZ") from None


# SimConfig field -> the option that sets it, so config errors name what the user typed
_OPTION_OF_FIELD = {"count": "--count", "persona": "--persona", "base_port": "--base-port", "instance": "--instance",
                    "speedup": "--speedup", "home": "--home", "spawns_enu": "--spawn", "signing_key": "--signing-key",
                    "gcs_sysid": "--gcs-sysid", "listen_base": "--listen-port", "target_base": "--target-port",
                    "listen_addr": "--listen-addr", "target_addr": "--target-addr",
                    "wind_enu": "--wind", "gust_std": "--gust", "gust_length": "--gust-length", "airframe_spread": "--airframe-spread", "gps_noise": "--gps-noise", "rates_hz": "--rate", "gcs_rates_hz": "--gcs-rate",
                    "motor_faults": "--motor-fail", "params": "--param", "seed": "--seed",
                    "gcs_port": "--gcs-port", "gcs_local_base": "--gcs-local-port", "tcp_base": "--tcp-port",
                    "airframe": "--airframe"}


def _motor_fault(text: str) -> tuple[int, int, float, float]:
    parts = text.split(",")
    try:
        if len(parts) not in (3, 4):
            raise ValueError
        return int(parts[0]), int(parts[1]), float(parts[2]), float(parts[3]) if len(parts) == 4 else 0.0
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not VEHICLE,MOTOR,TIME[,HEALTH]") from None


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="sim-vehicle", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--count", type=_int_range(1, 1000), default=1, help="number of vehicles (default 1)")
    p.add_argument("--persona", choices=sorted(PERSONAS), default="px4", help="autopilot to emulate (default px4)")
    p.add_argument("--airframe", choices=list(MODELS), default=None,
                   help="vehicle model: airframe, controller tuning and estimator error (default: the persona's "
                        "real SITL, px4-sih or arducopter-sitl; ideal: stiff, drag-compensated, exact estimate)")
    p.add_argument("--base-port", type=_int_range(1, 65535), default=PX4_BASE_PORT,
                   help=f"vehicle i sends to BASE+K+i and listens on BASE+{PX4_LISTEN_OFFSET}+K+i"
                        f" (default {PX4_BASE_PORT})")
    p.add_argument("--instance", type=_int_range(0, 249), default=0, help="first instance number K (sysid K+1)")
    p.add_argument("--speedup", type=_speedup, default=1.0, help="sim time / wall time (default 1; inf = max)")
    p.add_argument("--home", type=_floats(3, "LAT,LON,ALT"), default=PX4_SITL_HOME, metavar="LAT,LON,ALT",
                   help="shared home, degrees and metres AMSL (default PX4 SITL's)")
    p.add_argument("--spawn", type=_floats(3, "X,Y,Z (ENU metres)"), action="append", default=[], metavar="X,Y,Z",
                   help="spawn X,Y,Z in ENU metres from home, once per vehicle (default: 2 m apart along east)")
    key = p.add_mutually_exclusive_group()
    key.add_argument("--signing-key", type=_key, metavar="HEX", help="MAVLink 2 signing secret, 64 hex characters")
    key.add_argument("--signing-key-file", type=_key_file, metavar="PATH",
                     help="read the signing secret (64 hex characters) from a file, so it is not on the "
                          "command line (visible in ps)")
    p.add_argument("--gcs-sysid", type=_int_range(1, 255), help="accept commands/setpoints only from this system id")
    p.add_argument("--listen-addr", default="127.0.0.1", help="address to listen on (default 127.0.0.1; 0.0.0.0 for all)")
    p.add_argument("--target-addr", default="127.0.0.1", help="address telemetry is sent to (default 127.0.0.1)")
    p.add_argument("--listen-port", type=_int_range(1, 65535), help="listen port base instead of BASE+40 (vehicle K+i: PORT+K+i)")
    p.add_argument("--target-port", type=_int_range(1, 65535), help="send port base instead of BASE (vehicle K+i: PORT+K+i)")
    p.add_argument("--wind", type=_floats(3, "E,N,U (m/s)"), default=(0.0, 0.0, 0.0), metavar="E,N,U",
                   help="constant wind, m/s")
    p.add_argument("--gust", type=_nonneg(10.0), default=0.0, help="gust standard deviation, m/s")
    p.add_argument("--gust-length", type=_nonneg(1e4), default=0.0, metavar="M",
                   help="gusts as one field over space correlated over M metres (default 0: each vehicle its own)")
    p.add_argument("--airframe-spread", type=_nonneg(0.5), default=0.0, metavar="F",
                   help="each vehicle's mass, drag and rotor thrust drawn within +-F of the model's (seeded per "
                        "vehicle; the controllers fly the nominal airframe)")
    p.add_argument("--gps-noise", type=_nonneg(50.0), default=0.0, help="telemetry position noise std, m")
    p.add_argument("--motor-fail", type=_motor_fault, action="append", default=[], metavar="V,M,T[,H]",
                   help="fault: vehicle V's (0-based in this process) motor M (1-4) drops to thrust fraction H "
                        "(default 0) at sim time T s; repeatable")
    p.add_argument("--param", type=_param, action="append", default=[], metavar="NAME=VALUE",
                   help="set a parameter on every vehicle at start, e.g. SIM_BAT_DRAIN=60 (PX4 SITL's fast battery "
                        "drain) or SYS_FAILURE_EN=1 (allow MAV_CMD_INJECT_FAILURE); repeatable")
    p.add_argument("--rate", type=_rate, action="append", default=[], metavar="NAME=HZ",
                   help="stream rate in sim-time Hz, e.g. ATTITUDE=50 (0 = off); repeatable")
    p.add_argument("--seed", type=_int_range(0, 2**31 - 1), default=0, help="random seed (gusts, noise)")
    gcs = p.add_argument_group("ground-station link (besides the API link), as the real SITLs have")
    gcs.add_argument("--no-gcs-link", action="store_true", help="API link only")
    gcs.add_argument("--gcs-port", type=_int_range(1, 65535), default=GCS_PORT,
                     help=f"PX4: the GCS link sends to TARGET-ADDR:PORT (default {GCS_PORT}, QGroundControl's)")
    gcs.add_argument("--gcs-local-port", type=_int_range(1, 65535), default=PX4_GCS_LOCAL_BASE,
                     help=f"PX4: vehicle K+i's GCS link sends from and listens on PORT+K+i (default {PX4_GCS_LOCAL_BASE})")
    gcs.add_argument("--tcp-port", type=_int_range(1, 65535), default=AP_TCP_BASE,
                     help=f"ArduPilot: vehicle K+i serves MAVLink on TCP PORT+10(K+i), like SITL's SERIAL0 "
                          f"(default {AP_TCP_BASE}; e.g. mavproxy.py --master tcp:127.0.0.1:{AP_TCP_BASE})")
    gcs.add_argument("--gcs-rate", type=_rate, action="append", default=[], metavar="NAME=HZ",
                     help="a GCS-link stream's rate instead of the persona's default (PX4's normal mode; "
                          "ArduPilot: HEARTBEAT only), e.g. PX4 SITL's px4-rc.mavlink LOCAL_POSITION_NED=50; repeatable")
    return p


_VECTOR_OPTIONS = ("--spawn", "--home", "--wind")


def _attach_vectors(argv: list[str]) -> list[str]:
    """'--spawn -3,6,0' -> '--spawn=-3,6,0': argparse would take '-3,6,0' for an option."""
    out, it = [], iter(argv)
    for arg in it:
        nxt = next(it, None) if arg in _VECTOR_OPTIONS else None
        out.append(f"{arg}={nxt}" if nxt is not None else arg)
    return out


def config_from_args(argv=None) -> SimConfig:
    p = build_parser()
    a = p.parse_args(_attach_vectors(sys.argv[1:] if argv is None else list(argv)))
    if a.spawn and len(a.spawn) != a.count:
        p.error(f"argument --spawn: given {len(a.spawn)} times, --count is {a.count}")
    key = a.signing_key if a.signing_key is not None else a.signing_key_file
    try:
        return SimConfig(count=a.count, persona=a.persona, base_port=a.base_port, instance=a.instance,
                         speedup=a.speedup, home=a.home, spawns_enu=tuple(a.spawn), signing_key=key,
                         gcs_sysid=a.gcs_sysid, listen_addr=a.listen_addr, target_addr=a.target_addr,
                         listen_base=a.listen_port, target_base=a.target_port, wind_enu=a.wind, gust_std=a.gust, gust_length=a.gust_length, airframe_spread=a.airframe_spread,
                         gps_noise=a.gps_noise, rates_hz=tuple(a.rate), motor_faults=tuple(a.motor_fail),
                         params=tuple(a.param), seed=a.seed, gcs_link=not a.no_gcs_link, gcs_port=a.gcs_port,
                         gcs_local_base=a.gcs_local_port, tcp_base=a.tcp_port, gcs_rates_hz=tuple(a.gcs_rate),
                         airframe=a.airframe)
    except ValueError as e:
        field, _, why = str(e).partition(": ")
        p.error(f"argument {_OPTION_OF_FIELD.get(field, field)}: {why}")


def main(argv=None) -> int:
    config = config_from_args(argv)
    try:
        server = SimServer(config)
    except OSError as e:
        print(f"sim-vehicle: error: {e}", file=sys.stderr)
        return 1
    signal.signal(signal.SIGINT, lambda *_: server.stop())
    signal.signal(signal.SIGTERM, lambda *_: server.stop())
    for i in range(config.count):
        la, lp = config.listen(i)
        ta, tp = config.target(i)
        print(f"vehicle {config.instance + i}: sysid {config.sysid(i)} {config.persona} "
              f"sends to {ta}:{tp} listens on {la}:{lp}")
        link = server.gcs_links[i] if server.gcs_links else None
        if link is not None:
            addr, port = link.listener.getsockname() if isinstance(link, TcpLink) else link.sock.getsockname()
            print(f"vehicle {config.instance + i}: GCS link " + (f"tcp {addr}:{port}" if isinstance(link, TcpLink) else
                  f"udp {addr}:{port} -> {link.target[0]}:{link.target[1]}"))
    for warning in server.warnings:
        print(f"sim-vehicle: warning: {warning}", file=sys.stderr, flush=True)
    print(f"sim-vehicle ready: {config.count} vehicle(s), speedup {config.speedup:g}, airframe {config.airframe_name}",
          flush=True)
    try:
        server.run()
    finally:
        server.close()
    st = server.stats
    print(f"sim-vehicle stopped: {st.sim_s:.1f} s sim in {st.wall_s:.1f} s wall "
          f"(real-time factor {st.real_time_factor:.2f}, {st.rebases} slow-downs)")
    for i in range(config.count):
        counts = " ".join(f"{k}={v}" for k, v in server.counters(i).items())
        print(f"vehicle {config.instance + i}: {counts}", flush=True)
    if argv is None:
        # the command, about to exit: the interpreter's last garbage collection walks numba's
        # compiled kernels, 0.3 s of CPU (more on a loaded host); frozen objects are not
        # collected (atexit handlers and the flush of sys.stdout/stderr still run)
        gc.freeze()
    return 0
