"""Onboard parameters of the simulated autopilot, and their MAVLink wire encoding.

A persona (PX4 or ArduPilot) declares its parameter table with the names, units and ranges its
real counterpart uses. Values for all N vehicles live in one (n, n_params) float array so the
autopilot reads a parameter for the whole fleet as one column (vectorised checks), while the
parameter protocol reads/writes single cells.

Wire encoding (PARAM_VALUE.param_value is a float32):
- bytewise (PX4): an INT32 parameter's bits are copied into the float field unchanged;
- C cast (ArduPilot): the integer is converted to the nearest float.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np

MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9


@dataclass(frozen=True)
class ParamDef:
    """One parameter: name as on the wire (<= 16 chars), kind 'f' (REAL32) or 'i' (INT32)."""
    name: str
    kind: str
    default: float
    lo: float
    hi: float
    unit: str
    doc: str

    def __post_init__(self):
        if len(self.name) > 16:
            raise ValueError(f"param name {self.name!r} longer than 16 characters")
        if self.kind not in ("f", "i"):
            raise ValueError(f"param {self.name}: kind must be 'f' or 'i', got {self.kind!r}")
        if not (self.lo <= self.default <= self.hi):
            raise ValueError(f"param {self.name}: default {self.default} outside [{self.lo}, {self.hi}]")

    @property
    def mav_type(self) -> int:
        return MAV_PARAM_TYPE_INT32 if self.kind == "i" else MAV_PARAM_TYPE_REAL32


def encode_value(value: float, pdef: ParamDef, bytewise: bool) -> float:
    """Stored value -> PARAM_VALUE.param_value float."""
    if pdef.kind == "f":
        return float(value)
    if bytewise:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(int(value))


def decode_value(wire: float, pdef: ParamDef, bytewise: bool) -> float:
    """PARAM_SET.param_value float -> stored value (raises ValueError when not representable)."""
    if pdef.kind == "f":
        return float(wire)
    if bytewise:
        return float(struct.unpack("<i", struct.pack("<f", wire))[0])
    if not math.isfinite(wire):
        raise ValueError(f"{pdef.name}: integer parameter got non-finite value {wire}")
    return float(round(wire))


class ParamStore:
    """Values of one parameter table for n vehicles."""

    def __init__(self, n: int, table: tuple[ParamDef, ...]):
        self.defs = table
        self.index = {p.name: k for k, p in enumerate(table)}
        if len(self.index) != len(table):
            raise ValueError("duplicate parameter names in table")
        self.values = np.tile(np.array([p.default for p in table], dtype=float), (n, 1))

    def __len__(self) -> int:
        return len(self.defs)

    def col(self, name: str) -> np.ndarray:
        """(n,) values of one parameter for all vehicles (a view)."""
        return self.values[:, self.index[name]]

    def get(self, i: int, name: str) -> float:
        return float(self.values[i, self.index[name]])

    def set(self, i: int, name: str, value: float) -> float:
        """Set vehicle i's parameter; raises KeyError (unknown name) or ValueError (bad value)."""
        pdef = self.defs[self.index[name]]
        if not math.isfinite(value):
            raise ValueError(f"{name}: value {value} is not finite")
        if not (pdef.lo <= value <= pdef.hi):
            raise ValueError(f"{name}: value {value:g} outside [{pdef.lo:g}, {pdef.hi:g}] {pdef.unit}")
        if pdef.kind == "i" and value != int(value):
            raise ValueError(f"{name}: integer parameter got {value}")
        self.values[i, self.index[name]] = value
        return value
