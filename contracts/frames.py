"""The one place where frames are converted.

Inside the coordinator and in configs everything is ENU metres (x east, y north, z up).
On the MAVLink wire (and inside the simulated autopilot, like PX4) it is NED
(x north, y east, z down). Geodetic conversion uses PX4's local projection
(azimuthal equidistant about a reference point, spherical Earth), which is what
PX4 and ArduPilot use between GLOBAL_POSITION_INT and LOCAL_POSITION_NED.

All functions accept (..., 3) arrays (one row per vehicle) and return new arrays.
"""
from __future__ import annotations

import numpy as np

EARTH_RADIUS_M = 6371000.0  # PX4 CONSTANTS_RADIUS_OF_EARTH

# ENU <-> NED is a swap of x/y and a sign flip of z; the matrix is its own inverse.
_SWAP = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def enu_to_ned(v_enu: np.ndarray) -> np.ndarray:
    """Vectors (positions, velocities, accelerations) from ENU to NED."""
    return np.asarray(v_enu, dtype=float) @ _SWAP.T


def ned_to_enu(v_ned: np.ndarray) -> np.ndarray:
    """Vectors from NED to ENU."""
    return np.asarray(v_ned, dtype=float) @ _SWAP.T


def yaw_enu_to_ned(yaw_enu: np.ndarray | float) -> np.ndarray:
    """Heading angle: ENU yaw is counter-clockwise from east, NED yaw clockwise from north."""
    return np.mod(np.pi / 2 - np.asarray(yaw_enu, dtype=float) + np.pi, 2 * np.pi) - np.pi


def yaw_ned_to_enu(yaw_ned: np.ndarray | float) -> np.ndarray:
    return yaw_enu_to_ned(yaw_ned)  # the mapping pi/2 - yaw is an involution


def ned_offset_to_geodetic(ref_lat_deg: float, ref_lon_deg: float, ref_alt_m: float,
                           ned: np.ndarray) -> np.ndarray:
    """Local NED offsets (..., 3) from a reference point to (..., 3) [lat_deg, lon_deg, alt_m AMSL]."""
    ned = np.asarray(ned, dtype=float)
    lat0, lon0 = np.radians(ref_lat_deg), np.radians(ref_lon_deg)
    x = ned[..., 0] / EARTH_RADIUS_M
    y = ned[..., 1] / EARTH_RADIUS_M
    c = np.hypot(x, y)
    with np.errstate(invalid="ignore", divide="ignore"):
        sin_c, cos_c = np.sin(c), np.cos(c)
        lat = np.where(c > 0, np.arcsin(cos_c * np.sin(lat0) + x * sin_c * np.cos(lat0) / np.where(c > 0, c, 1.0)), lat0)
        lon = np.where(c > 0, lon0 + np.arctan2(y * sin_c, c * np.cos(lat0) * cos_c - x * np.sin(lat0) * sin_c), lon0)
    return np.stack([np.degrees(lat), np.degrees(lon), ref_alt_m - ned[..., 2]], axis=-1)


def geodetic_to_ned_offset(ref_lat_deg: float, ref_lon_deg: float, ref_alt_m: float,
                           lla: np.ndarray) -> np.ndarray:
    """Points (..., 3) [lat_deg, lon_deg, alt_m] to local NED offsets from the reference point."""
    lla = np.asarray(lla, dtype=float)
    lat0, lon0 = np.radians(ref_lat_deg), np.radians(ref_lon_deg)
    lat, lon = np.radians(lla[..., 0]), np.radians(lla[..., 1])
    cos_dlon = np.cos(lon - lon0)
    arg = np.clip(np.sin(lat0) * np.sin(lat) + np.cos(lat0) * np.cos(lat) * cos_dlon, -1.0, 1.0)
    c = np.arccos(arg)
    k = np.where(np.abs(c) > 0, c / np.where(np.sin(c) == 0, 1.0, np.sin(c)), 1.0)
    north = k * (np.cos(lat0) * np.sin(lat) - np.sin(lat0) * np.cos(lat) * cos_dlon) * EARTH_RADIUS_M
    east = k * np.cos(lat) * np.sin(lon - lon0) * EARTH_RADIUS_M
    return np.stack([north, east, ref_alt_m - lla[..., 2]], axis=-1)
