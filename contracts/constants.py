"""Conventions both ends of the wire share: PX4's SITL port layout and home, PX4's custom_mode, g.

PX4 SITL layout (also sim-vehicle's and `formation run`'s): vehicle i sends to PX4_BASE_PORT + i
(where the ground station listens) and listens on PX4_BASE_PORT + PX4_LISTEN_OFFSET + i, system
id i + 1. The layout holds at most PX4_LISTEN_OFFSET vehicles per base port: vehicle 40 would
send to vehicle 0's listen port.
"""
from __future__ import annotations

PX4_BASE_PORT = 14540
PX4_LISTEN_OFFSET = 40
# Ground-station links: PX4 SITL instance i also sends its GCS stream set to GCS_PORT from local
# port PX4_GCS_LOCAL_BASE + i; ArduPilot SITL instance I serves SERIAL0 on TCP
# AP_TCP_BASE + AP_TCP_STEP * I (MAVProxy --master tcp:127.0.0.1:5760).
GCS_PORT = 14550
PX4_GCS_LOCAL_BASE = 18570
AP_TCP_BASE = 5760
AP_TCP_STEP = 10

PX4_SITL_HOME = (47.397742, 8.545594, 488.0)   # PX4 SITL's default home (lat, lon deg, alt m AMSL)
GRAVITY_MPS2 = 9.80665                          # standard gravity (PX4 CONSTANTS_ONE_G)


# px4_custom_mode.h: custom_mode = main_mode << 16 | sub_mode << 24
def px4_custom_mode(main: int, sub: int = 0) -> int:
    """HEARTBEAT / SET_MODE custom_mode of PX4 main mode ``main``, sub mode ``sub``."""
    return (main << 16) | (sub << 24)


def px4_split_custom_mode(custom_mode: int) -> tuple[int, int]:
    """(main_mode, sub_mode) of a PX4 custom_mode."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
