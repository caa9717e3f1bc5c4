"""The autopilot state machine, personas and parameter encoding, in process (no sockets).

Messages are packed and parsed by pymavlink so they carry a real header (source system).
"""
import math
import struct

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from contracts.constants import px4_custom_mode, px4_split_custom_mode
from contracts.frames import ned_offset_to_geodetic
from sim_vehicle.params import ParamDef, ParamStore, decode_value, encode_value
from sim_vehicle.personas import ArduPilot, Mode, PX4, SetpointError, make_persona
from sim_vehicle.server import SimConfig, SimServer
from simproc import IDEAL

NAN = math.nan
LOCAL_NED = mav.MAV_FRAME_LOCAL_NED


class Rig:
    """A socketless SimServer with a ground station that packs real MAVLink frames."""

    def __init__(self, persona="px4", count=1, **cfg):
        cfg.setdefault("airframe", IDEAL)   # the autopilot logic, on vehicles that fly exactly
        self.out = []
        self.sim = SimServer(SimConfig(count=count, persona=persona, **cfg), send=lambda i, m: self.out.append((i, m)))
        self.ap = self.sim.autopilot
        self._enc = {}

    def feed(self, msg, i=0, src=255):
        enc = self._enc.setdefault(src, mav.MAVLink(None, srcSystem=src, srcComponent=190))
        parsed = mav.MAVLink(None).parse_buffer(msg.pack(enc))
        self.ap.handle(i, parsed[0])

    def cmd(self, command, *params, i=0, src=255):
        p = list(params) + [0.0] * (7 - len(params))
        self.out.clear()
        self.feed(mav.MAVLink_command_long_message(i + 1, 1, command, 0, *p), i, src)
        acks = [m for _, m in self.out if m.get_type() == "COMMAND_ACK" and m.command == command]
        assert len(acks) == 1, "exactly one COMMAND_ACK per command"
        return acks[0].result

    def texts(self):
        return [m.text for _, m in self.out if m.get_type() == "STATUSTEXT"]

    def setpoint(self, mask=3576, pos=(0, 0, 0), vel=(0, 0, 0), acc=(0, 0, 0), yaw=0.0, i=0, src=255, frame=LOCAL_NED):
        self.feed(mav.MAVLink_set_position_target_local_ned_message(0, i + 1, 1, frame, mask, *pos, *vel, *acc,
                                                                     yaw, 0.0), i, src)

    def run(self, seconds, stream=None):
        """Advance sim time; `stream(rig)` is called every 0.1 s (a 10 Hz setpoint stream)."""
        steps = int(round(seconds * 250))
        for k in range(0, steps, 25):
            if stream is not None:
                stream(self)
            self.sim.step(min(25, steps - k))

    @property
    def pos(self):
        return self.sim.fleet.pos[0]

    def takeoff(self, alt):
        """PX4: arm + NAV_TAKEOFF (param7 is AMSL), then climb."""
        assert self.cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
        amsl = self.ap.vehicle_home_lla[0, 2] + alt
        assert self.cmd(mav.MAV_CMD_NAV_TAKEOFF, *[NAN] * 6, amsl) == mav.MAV_RESULT_ACCEPTED
        self.run_until(lambda: not self.ap.taking_off[0], 15.0)
        self.run(0.5)

    def run_until(self, done, max_seconds):
        t_end = self.sim.fleet.t + max_seconds
        while not done():
            assert self.sim.fleet.t < t_end, "condition not reached in sim time"
            self.run(0.1)


# ---------------------------------------------------------------- personas --
def test_px4_custom_mode_encoding_round_trip():
    px4 = PX4()
    assert px4.encode_mode(Mode.OFFBOARD) == 6 << 16
    assert px4.encode_mode(Mode.LOITER) == (4 << 16) | (3 << 24)
    assert px4_split_custom_mode(px4_custom_mode(4, 6)) == (4, 6)
    for mode in (Mode.MANUAL, Mode.ALTCTL, Mode.POSCTL, Mode.TAKEOFF, Mode.LOITER, Mode.RTL, Mode.LAND, Mode.OFFBOARD):
        cm = px4.encode_mode(mode)
        assert px4.decode_custom_mode(cm) == mode
        main, sub = px4_split_custom_mode(cm)
        assert px4.decode_set_mode_command(1.0, main, sub) == mode
    assert px4.decode_set_mode_command(0.0, 6, 0) is None     # custom-mode flag missing
    assert px4.decode_set_mode_command(1.0, 4, 9) is None     # no such AUTO sub mode


def test_ardupilot_mode_numbers():
    ap = ArduPilot()
    for name, number in (("STABILIZE", 0), ("AUTO", 3), ("GUIDED", 4), ("LOITER", 5), ("RTL", 6), ("LAND", 9),
                         ("BRAKE", 17)):
        mode = ap.decode_custom_mode(number)
        assert ap.mode_name(mode) == name and ap.encode_mode(mode) == number
    assert ap.decode_set_mode_command(1.0, 4, 0) == Mode.GUIDED
    assert ap.decode_custom_mode(1) is None    # ACRO is not emulated
    with pytest.raises(ValueError, match="persona"):
        make_persona("inav")


ALL, NONE = (True, True, True), (False, False, False)


@pytest.mark.parametrize("mask, use", [
    (3576, (ALL, NONE, NONE)), (3527, (NONE, ALL, NONE)), (3520, (ALL, ALL, NONE)),
    (3072, (ALL, ALL, ALL)), (3135, (NONE, NONE, ALL)), (3079, (NONE, ALL, ALL)),
    (0x0FF8, (ALL, NONE, NONE)), (0x0FC7, (NONE, ALL, NONE)),   # DroneKit / MAVROS: FORCE_SET, no acceleration
])
def test_type_mask_groups_both_personas(mask, use):
    for persona in (PX4(), ArduPilot()):
        u = persona.decode_type_mask(mask, LOCAL_NED)
        assert (u.pos, u.vel, u.acc) == use and not u.yaw and not u.yaw_rate, persona.name


def test_type_mask_yaw_bits():
    for persona in (PX4(), ArduPilot()):
        assert persona.decode_type_mask(3576 - 1024, LOCAL_NED).yaw
        assert not persona.decode_type_mask(3576 - 1024, LOCAL_NED).yaw_rate
        assert persona.decode_type_mask(3576 - 2048, LOCAL_NED).yaw_rate


def test_px4_type_mask_per_axis():
    px4 = PX4()
    # position x/y with a climb rate: each ignore bit makes its own axis NaN (mavlink_receiver.cpp)
    u = px4.decode_type_mask(4 | 8 | 16 | 448 | 3072, LOCAL_NED)
    assert (u.pos, u.vel, u.acc) == ((True, True, False), (False, False, True), NONE)
    u = px4.decode_type_mask(3128, LOCAL_NED)      # position + acceleration: PX4 takes any subset
    assert (u.pos, u.vel, u.acc) == (ALL, NONE, ALL)
    # BODY_NED: no position; velocity whole or not at all
    assert px4.decode_type_mask(3527, mav.MAV_FRAME_BODY_NED).vel == ALL
    for bad, frame, why in ((3135 | 512, LOCAL_NED, "force"), (3583, LOCAL_NED, "no position"),
                            (3576, mav.MAV_FRAME_BODY_NED, "no position"),
                            (7 | 32 | 448 | 3072, mav.MAV_FRAME_BODY_NED, "no position")):
        with pytest.raises(SetpointError, match=why):
            px4.decode_type_mask(bad, frame)


def test_ardupilot_type_mask_groups_any_bit_ignores():
    ap = ArduPilot()
    # GCS_Mavlink.cpp: one ignore bit of a group ignores the whole group
    u = ap.decode_type_mask(1 | 448 | 3072, LOCAL_NED)
    assert (u.pos, u.vel, u.acc) == (NONE, ALL, NONE)
    for bad, why in ((3128, "position\\+acceleration"), (3135 | 512, "force"), (3576 | 1, "no position"),
                     (4 | 8 | 16 | 448 | 3072, "no position"), (3583, "no position")):
        with pytest.raises(SetpointError, match=why):
            ap.decode_type_mask(bad, LOCAL_NED)


# ------------------------------------------------------------------ params --
def test_px4_bytewise_and_ardupilot_cast_encoding():
    pdef = ParamDef("COM_OBL_RC_ACT", "i", 0, 0, 5, "", "")
    wire = encode_value(4, pdef, bytewise=True)
    assert struct.pack("<f", wire) == struct.pack("<i", 4)      # the int's bits, not 4.0
    assert decode_value(wire, pdef, bytewise=True) == 4
    assert encode_value(4, pdef, bytewise=False) == 4.0
    assert decode_value(4.0, pdef, bytewise=False) == 4
    fdef = ParamDef("MIS_TAKEOFF_ALT", "f", 2.5, 0, 1000, "m", "")
    assert encode_value(7.5, fdef, bytewise=True) == 7.5


def test_param_store_rejects_bad_values_by_name():
    store = ParamStore(2, PX4.params)
    with pytest.raises(ValueError, match="MPC_XY_VEL_MAX"):
        store.set(0, "MPC_XY_VEL_MAX", 500.0)
    with pytest.raises(ValueError, match="not finite"):
        store.set(0, "MIS_TAKEOFF_ALT", NAN)
    store.set(1, "MIS_TAKEOFF_ALT", 7.0)
    assert store.col("MIS_TAKEOFF_ALT").tolist() == [2.5, 7.0]


def test_param_set_over_mavlink_changes_limits_and_uses_bytewise_ints():
    rig = Rig("px4")
    rig.feed(mav.MAVLink_param_set_message(1, 1, b"MPC_TILTMAX_AIR", 30.0, mav.MAV_PARAM_TYPE_REAL32))
    assert rig.sim.limits.tilt_max[0] == pytest.approx(math.radians(30.0))
    wire = struct.unpack("<f", struct.pack("<i", 4))[0]
    rig.out.clear()
    rig.feed(mav.MAVLink_param_set_message(1, 1, b"COM_OBL_RC_ACT", wire, mav.MAV_PARAM_TYPE_INT32))
    echo = [m for _, m in rig.out if m.get_type() == "PARAM_VALUE"][0]
    assert echo.param_type == mav.MAV_PARAM_TYPE_INT32 and struct.pack("<f", echo.param_value) == struct.pack("<i", 4)
    assert rig.ap.params.get(0, "COM_OBL_RC_ACT") == 4
    # an int parameter sent as REAL32 would be read bit-for-bit as garbage: refused, value kept
    rig.feed(mav.MAVLink_param_set_message(1, 1, b"COM_OBL_RC_ACT", 3.0, mav.MAV_PARAM_TYPE_REAL32))
    assert rig.ap.params.get(0, "COM_OBL_RC_ACT") == 4 and rig.ap.commands_rejected[0] == 1
    rig.out.clear()
    rig.feed(mav.MAVLink_param_request_list_message(1, 1))
    assert len([m for _, m in rig.out if m.get_type() == "PARAM_VALUE"]) == len(PX4.params)


def test_px4_sih_airframe_publishes_its_drag_as_px4_sih_does():
    """The px4-sih model answers SYS_AUTOSTART 10040 (sihsim_quadx), SIH_MASS and SIH_KDV as real
    PX4 SIH does (1 kg, 1 N/(m/s)), and PX4Strategy reads a 1 m/s^2 per m/s drag to feed forward from
    them; the ideal model is another airframe (4001) whose drag PX4 does not publish: 0, and SIH_*
    never asked."""
    from bridge.autopilots import PX4Strategy

    def reader(rig, asked):
        def get(name):
            asked.append(name)
            rig.out.clear()
            rig.feed(mav.MAVLink_param_request_read_message(1, 1, name.encode(), -1))
            answers = [m for _, m in rig.out if m.get_type() == "PARAM_VALUE"]
            assert len(answers) == 1, f"{name}: no PARAM_VALUE"
            return PX4Strategy().decode_param(answers[0].param_value, answers[0].param_type)
        return get

    asked = []
    assert PX4Strategy().uncompensated_drag_per_s(reader(Rig("px4", airframe="px4-sih"), asked)) == 1.0
    assert asked == ["SYS_AUTOSTART", "SIH_KDV", "SIH_MASS"]
    asked = []
    ideal = Rig("px4")
    assert PX4Strategy().uncompensated_drag_per_s(reader(ideal, asked)) == 0.0
    assert asked == ["SYS_AUTOSTART"] and "SIH_KDV" not in ideal.ap.params.index


# ---------------------------------------------------------- state machine --
def test_arming_checks_and_force_disarm():
    rig = Rig("px4")
    assert rig.cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, 2) == mav.MAV_RESULT_DENIED       # param1 not 0/1
    rig.takeoff(4.0)
    assert rig.pos[2] == pytest.approx(-4.0, abs=0.15)
    assert rig.cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mav.MAV_RESULT_DENIED
    assert any("not landed" in t for t in rig.texts())
    assert rig.cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196) == mav.MAV_RESULT_ACCEPTED
    assert not rig.ap.armed[0]
    rig.run(3.0)
    assert rig.pos[2] == 0.0                                                            # it fell
    assert rig.ap.commands_rejected[0] == 2


def test_takeoff_defaults_and_absurd_altitudes():
    rig = Rig("px4", home=(47.0, 8.0, 400.0))
    assert rig.cmd(mav.MAV_CMD_NAV_TAKEOFF, *[NAN] * 7) == mav.MAV_RESULT_DENIED        # not armed
    rig.feed(mav.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", 6.0, mav.MAV_PARAM_TYPE_REAL32))
    assert rig.cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    for alt_amsl in (400.0 - 1.0, 400.0 + 5000.0, math.inf):                            # below home, > 1 km, inf
        assert rig.cmd(mav.MAV_CMD_NAV_TAKEOFF, *[NAN] * 6, alt_amsl) == mav.MAV_RESULT_DENIED
    assert rig.ap.mode_name(0) == "POSCTL"
    assert rig.cmd(mav.MAV_CMD_NAV_TAKEOFF, *[NAN] * 7) == mav.MAV_RESULT_ACCEPTED      # NaN: MIS_TAKEOFF_ALT
    rig.run(8.0)
    assert rig.pos[2] == pytest.approx(-6.0, abs=0.15)
    assert rig.ap.mode_name(0) == "AUTO.LOITER"


def test_unknown_command_is_unsupported():
    rig = Rig("px4")
    assert rig.cmd(mav.MAV_CMD_DO_SET_SERVO, 1, 1500) == mav.MAV_RESULT_UNSUPPORTED


def test_offboard_needs_one_setpoint_within_com_of_loss_t():
    rig = Rig("px4")
    # PX4 (Commander.cpp, DO_SET_MODE): a refused mode change is TEMPORARILY_REJECTED
    assert rig.cmd(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0) == mav.MAV_RESULT_TEMPORARILY_REJECTED
    assert any("Offboard denied" in t for t in rig.texts())
    rig.setpoint(pos=(0, 0, -3))
    rig.run(1.2)
    assert rig.cmd(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0) == mav.MAV_RESULT_TEMPORARILY_REJECTED   # older than 1 s
    # offboardCheck.cpp: a single setpoint younger than COM_OF_LOSS_T is the offboard signal
    rig.setpoint(pos=(0, 0, -3))
    rig.run(0.5)
    assert rig.cmd(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0) == mav.MAV_RESULT_ACCEPTED
    assert rig.ap.mode_name(0) == "OFFBOARD"


def test_px4_offboard_takeoff_from_ground_then_failsafe_hold():
    """Armed on the ground + OFFBOARD: it climbs following the setpoints; when they stop for
    COM_OF_LOSS_T it holds (COM_OBL_RC_ACT 0)."""
    rig = Rig("px4")
    climb = lambda r: r.setpoint(pos=(1, 0, -3))  # noqa: E731
    rig.run(0.3, stream=climb)
    assert rig.cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    assert rig.cmd(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0) == mav.MAV_RESULT_ACCEPTED
    rig.run(6.0, stream=climb)
    assert np.allclose(rig.pos, (1, 0, -3), atol=0.1)
    rig.out.clear()
    rig.run(0.8)
    assert rig.ap.mode_name(0) == "OFFBOARD"           # 1.0 s not yet elapsed
    rig.run(0.5)
    assert rig.ap.mode_name(0) == "AUTO.LOITER"
    assert any("offboard setpoints lost" in t for t in rig.texts())
    rig.run(3.0)
    assert np.allclose(rig.pos, (1, 0, -3), atol=0.15)


def test_offboard_loss_land_option():
    rig = Rig("px4")
    rig.feed(mav.MAVLink_param_set_message(1, 1, b"COM_OBL_RC_ACT", struct.unpack("<f", struct.pack("<i", 4))[0],
                                           mav.MAV_PARAM_TYPE_INT32))
    rig.feed(mav.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 2.0, mav.MAV_PARAM_TYPE_REAL32))
    rig.takeoff(3.0)
    rig.run(0.3, stream=lambda r: r.setpoint(pos=(0, 0, -3)))
    assert rig.cmd(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0) == mav.MAV_RESULT_ACCEPTED
    rig.run(1.8)
    assert rig.ap.mode_name(0) == "OFFBOARD"
    rig.run(0.4)
    assert rig.ap.mode_name(0) == "AUTO.LAND"
    rig.run_until(lambda: not rig.ap.armed[0], 15.0)
    assert rig.pos[2] == 0.0


def test_bad_setpoints_rejected_and_counted():
    rig = Rig("px4")
    rig.takeoff(3.0)
    rig.run(0.3, stream=lambda r: r.setpoint(pos=(0, 0, -3)))
    assert rig.cmd(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0) == mav.MAV_RESULT_ACCEPTED
    rig.out.clear()
    bad = [dict(pos=(NAN, 0, -3)), dict(pos=(math.inf, 0, -3)), dict(pos=(2e4, 0, -3)),
           dict(mask=3527, vel=(500, 0, 0)), dict(mask=3135 | 512), dict(frame=mav.MAV_FRAME_GLOBAL_INT)]
    rig.run(2.0, stream=lambda r: [r.setpoint(pos=(0, 0, -3))] + [r.setpoint(**b) for b in bad])
    assert rig.ap.setpoints_rejected[0] == 20 * len(bad)
    assert np.allclose(rig.pos, (0, 0, -3), atol=0.1)
    # STATUSTEXT rate-limited: about one per second, not one per bad setpoint
    assert 1 <= len([t for t in rig.texts() if t.startswith("Setpoint rejected")]) <= 3


def _ardupilot_in_guided_air(alt=3.0):
    rig = Rig("ardupilot")
    assert rig.cmd(mav.MAV_CMD_DO_SET_MODE, 1, 4) == mav.MAV_RESULT_ACCEPTED
    assert rig.cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    assert rig.cmd(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, 0, 0, alt) == mav.MAV_RESULT_ACCEPTED
    rig.run_until(lambda: not rig.ap.taking_off[0], 15.0)
    return rig


def test_ardupilot_guided_flies_force_set_masks_and_stops_on_unusable_one():
    rig = _ardupilot_in_guided_air()
    rig.setpoint(mask=0x0FF8, pos=(2, 0, -3))          # DroneKit's position mask, sent once
    rig.run(5.0)
    assert np.allclose(rig.pos, (2, 0, -3), atol=0.1)
    rig.setpoint(mask=0x0FC7, vel=(0, 1, 0))           # its velocity mask
    rig.run(2.0)
    assert rig.sim.fleet.vel[0][1] == pytest.approx(1.0, abs=0.1)
    assert rig.ap.setpoints_rejected[0] == 0
    # position + acceleration: ArduCopter re-initialises GUIDED, i.e. stops where it is
    rig.setpoint(mask=3128, pos=(0, 0, -10), acc=(1, 0, 0))
    rig.run(3.0)
    assert rig.ap.setpoints_rejected[0] == 1
    assert np.linalg.norm(rig.sim.fleet.vel[0]) < 0.1 and rig.pos[2] == pytest.approx(-3.0, abs=0.2)


def test_px4_offboard_per_axis_mask():
    rig = Rig("px4")
    rig.takeoff(3.0)
    hold = lambda r: r.setpoint(mask=0x0FF8, pos=(0, 0, -3))   # noqa: E731
    rig.run(0.3, stream=hold)
    assert rig.cmd(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0) == mav.MAV_RESULT_ACCEPTED
    # x/y position with a climb rate: z position, vx, vy ignored bit by bit
    rig.run(3.0, stream=lambda r: r.setpoint(mask=4 | 8 | 16 | 448 | 3072, pos=(2, 1, 0), vel=(0, 0, -0.5)))
    assert rig.pos[:2] == pytest.approx((2, 1), abs=0.15)
    assert rig.sim.fleet.vel[0][2] == pytest.approx(-0.5, abs=0.1) and rig.pos[2] < -3.8
    assert rig.ap.setpoints_rejected[0] == 0


def _lla(rig, local_ned):
    """lat, lon (deg), alt AMSL of a point in vehicle 0's local NED."""
    return ned_offset_to_geodetic(*rig.ap.home_lla, rig.ap.spawn_ned[0] + np.asarray(local_ned, float))


def _global_target(rig, frame, local_ned, alt, mask=3576, vel=(0, 0, 0)):
    lat, lon, _ = _lla(rig, local_ned)
    rig.feed(mav.MAVLink_set_position_target_global_int_message(0, 1, 1, frame, mask, round(lat * 1e7),
                                                                round(lon * 1e7), alt, *vel, 0, 0, 0, 0, 0))


def test_global_int_targets_ardupilot_guided():
    rig = _ardupilot_in_guided_air()
    _global_target(rig, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, (3, 2, 0), 4.0)
    rig.run(6.0)
    assert np.allclose(rig.pos, (3, 2, -4), atol=0.1)
    amsl = rig.ap.vehicle_home_lla[0, 2] + 5.0
    _global_target(rig, mav.MAV_FRAME_GLOBAL_INT, (0, 3, 0), amsl)
    rig.run(6.0)
    assert np.allclose(rig.pos, (0, 3, -5), atol=0.1)
    _global_target(rig, mav.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT, (1, 1, 0), 3.0)   # flat ground at home
    rig.run(6.0)
    assert np.allclose(rig.pos, (1, 1, -3), atol=0.1)
    assert rig.ap.setpoints_rejected[0] == 0
    _global_target(rig, mav.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT, (5, 5, 0), 3.0, mask=3520)   # pos+vel: no
    assert rig.ap.setpoints_rejected[0] == 1


def test_global_int_targets_px4_offboard():
    rig = Rig("px4")
    rig.takeoff(3.0)
    amsl = rig.ap.vehicle_home_lla[0, 2] + 4.0
    go = lambda r: _global_target(r, mav.MAV_FRAME_GLOBAL_INT, (2, -1, 0), amsl)   # noqa: E731
    go(rig)
    assert rig.cmd(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0) == mav.MAV_RESULT_ACCEPTED
    rig.run(6.0, stream=go)
    assert np.allclose(rig.pos, (2, -1, -4), atol=0.1)
    rig.run(3.0, stream=lambda r: _global_target(r, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, (0, 0, 0), 3.0))
    assert np.allclose(rig.pos, (0, 0, -3), atol=0.15)
    assert rig.ap.setpoints_rejected[0] == 0
    _global_target(rig, mav.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT, (0, 0, 0), 3.0)   # SIH has no terrain estimate
    assert rig.ap.setpoints_rejected[0] == 1


def _reposition(rig, local_ned, alt, flags=1, frame=mav.MAV_FRAME_GLOBAL):
    lat, lon, _ = _lla(rig, local_ned)
    rig.out.clear()
    rig.feed(mav.MAVLink_command_int_message(1, 1, frame, mav.MAV_CMD_DO_REPOSITION, 0, 0, -1, flags, 0, NAN,
                                             round(lat * 1e7), round(lon * 1e7), alt))
    return next(m.result for _, m in rig.out if m.get_type() == "COMMAND_ACK")


def _guided_item(rig, local_ned, alt, frame=mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
    """MAVProxy's `guided LAT LON ALT`: a NAV_WAYPOINT MISSION_ITEM_INT with current = 2."""
    lat, lon, _ = _lla(rig, local_ned)
    rig.out.clear()
    rig.feed(mav.MAVLink_mission_item_int_message(1, 1, 0, frame, mav.MAV_CMD_NAV_WAYPOINT, 2, 0, 0, 0, 0, 0,
                                                  round(lat * 1e7), round(lon * 1e7), alt))
    return next(m.type for _, m in rig.out if m.get_type() == "MISSION_ACK")


def test_guided_mission_item_flies_ardupilot_in_guided_only():
    rig = _ardupilot_in_guided_air()
    assert _guided_item(rig, (5, -2, 0), 6.0) == mav.MAV_MISSION_ACCEPTED
    rig.run(8.0)
    assert np.allclose(rig.pos, (5, -2, -6), atol=0.15)
    assert rig.cmd(mav.MAV_CMD_DO_SET_MODE, 1, 17) == mav.MAV_RESULT_ACCEPTED    # BRAKE
    assert _guided_item(rig, (0, 0, 0), 3.0) == mav.MAV_MISSION_ERROR
    rig.run(3.0)
    assert rig.ap.mode_name(0) == "BRAKE" and np.allclose(rig.pos, (5, -2, -6), atol=0.15)


def test_do_reposition_px4_flies_in_auto_loiter():
    rig = Rig("px4")
    rig.takeoff(3.0)
    amsl = rig.ap.vehicle_home_lla[0, 2] + 6.0
    assert _reposition(rig, (4, 3, 0), amsl, flags=0) == mav.MAV_RESULT_UNSUPPORTED
    assert _reposition(rig, (4, 3, 0), amsl) == mav.MAV_RESULT_ACCEPTED
    assert rig.ap.mode_name(0) == "AUTO.LOITER"
    rig.run(8.0)
    assert np.allclose(rig.pos, (4, 3, -6), atol=0.15)


def test_do_reposition_ardupilot_switches_to_guided():
    rig = _ardupilot_in_guided_air()
    assert rig.cmd(mav.MAV_CMD_DO_SET_MODE, 1, 17) == mav.MAV_RESULT_ACCEPTED    # BRAKE
    rel = mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    assert _reposition(rig, (4, 3, 0), 5.0, flags=0, frame=rel) == mav.MAV_RESULT_DENIED
    assert _reposition(rig, (4, 3, 0), 5.0, frame=rel) == mav.MAV_RESULT_ACCEPTED
    assert rig.ap.mode_name(0) == "GUIDED"
    rig.run(6.0)
    assert np.allclose(rig.pos, (4, 3, -5), atol=0.1)
    assert _reposition(rig, (0, 0, 0), 3.0, flags=0, frame=rel) == mav.MAV_RESULT_ACCEPTED   # in GUIDED: no flag needed
    rig.run(6.0)
    assert np.allclose(rig.pos, (0, 0, -3), atol=0.1)


def test_body_ned_velocity_is_rotated_by_heading():
    rig = Rig("px4")
    rig.takeoff(3.0)
    yaw = math.pi / 2     # facing east
    hold = lambda r: r.setpoint(mask=3576 - 1024, pos=(0, 0, -3), yaw=yaw)  # noqa: E731
    rig.run(0.3, stream=hold)
    assert rig.cmd(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0) == mav.MAV_RESULT_ACCEPTED
    rig.run(4.0, stream=hold)
    rig.run(2.0, stream=lambda r: r.setpoint(mask=3527, vel=(1, 0, 0), frame=mav.MAV_FRAME_BODY_NED))
    v = rig.sim.fleet.vel[0]
    assert v[1] == pytest.approx(1.0, abs=0.1) and abs(v[0]) < 0.1     # forward = east


def test_gcs_sysid_filter():
    rig = Rig("px4", gcs_sysid=200)
    assert rig.cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, src=255) == mav.MAV_RESULT_DENIED
    assert not rig.ap.armed[0]
    rig.setpoint(pos=(0, 0, -3), src=255)
    assert rig.ap.setpoints_rejected[0] == 1
    assert rig.cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, src=200) == mav.MAV_RESULT_ACCEPTED


def test_geofence_altitude_breach_holds():
    rig = Rig("px4")
    rig.feed(mav.MAVLink_param_set_message(1, 1, b"GF_MAX_VER_DIST", 4.0, mav.MAV_PARAM_TYPE_REAL32))
    rig.out.clear()
    rig.takeoff(8.0)
    assert any("Geofence" in t for t in rig.texts())
    assert rig.ap.mode_name(0) == "AUTO.LOITER"
    assert -rig.pos[2] < 5.0


def test_ardupilot_guided_needs_takeoff_and_velocity_times_out():
    rig = Rig("ardupilot")
    assert rig.cmd(mav.MAV_CMD_DO_SET_MODE, 1, 4) == mav.MAV_RESULT_ACCEPTED
    assert rig.cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    rig.setpoint(pos=(0, 0, -3))
    rig.run(1.0)
    assert rig.pos[2] == 0.0
    assert rig.cmd(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, 0, 0, 3.0) == mav.MAV_RESULT_ACCEPTED
    rig.run(5.0)
    assert rig.pos[2] == pytest.approx(-3.0, abs=0.15)
    rig.setpoint(mask=3527, vel=(1.0, 0, 0))
    rig.run(2.5)
    assert rig.sim.fleet.vel[0, 0] == pytest.approx(1.0, abs=0.1)
    rig.run(2.5)
    assert abs(rig.sim.fleet.vel[0, 0]) < 0.15


def test_land_detector_and_auto_disarm_delay():
    rig = Rig("px4")
    rig.takeoff(2.0)
    assert rig.cmd(mav.MAV_CMD_NAV_LAND) == mav.MAV_RESULT_ACCEPTED
    t = 0.0
    while not rig.ap.landed[0] and t < 10:
        rig.run(0.1)
        t += 0.1
    assert rig.ap.landed[0] and rig.ap.armed[0]      # landed, COM_DISARM_LAND (2 s) not over yet
    rig.run(2.2)
    assert not rig.ap.armed[0]


def test_battery_drains_with_thrust():
    rig = Rig("px4")
    rig.run(1.0)
    idle_drain = rig.ap.consumed_mah[0]
    rig.takeoff(3.0)
    before = rig.ap.consumed_mah[0]
    rig.run(10.0)
    per_s = (rig.ap.consumed_mah[0] - before) / 10.0
    assert per_s > 20 * idle_drain                   # hover draws ~12 A, 3.3 mAh/s
    assert 2.0 < per_s < 5.0
    assert rig.ap.voltage[0] < 4 * 4.2 and rig.ap.remaining[0] < 1.0


def test_px4_sitl_battery_drain_is_linear_while_armed_down_to_its_floor():
    rig = Rig("px4", params=(("SIM_BAT_DRAIN", 20.0), ("SIM_BAT_MIN_PCT", 30.0)))
    rig.run(2.0)
    assert rig.ap.remaining[0] == 1.0                 # disarmed: no drain
    rig.takeoff(3.0)
    armed_s = rig.sim.fleet.t - 2.0
    assert rig.ap.remaining[0] == pytest.approx(1.0 - armed_s / 20.0, abs=0.01)
    rig.run(20.0)
    assert rig.ap.remaining[0] == pytest.approx(0.30)
    bat = rig.ap._msg_battery_status(0)
    assert bat.battery_remaining == 30


def test_param_option_rejects_unknown_names_and_bad_values():
    with pytest.raises(ValueError, match="params.*not a ardupilot parameter"):
        SimConfig(persona="ardupilot", params=(("SIM_BAT_DRAIN", 10.0),))
    with pytest.raises(ValueError, match="SIM_BAT_MIN_PCT=120.*in \\[0, 100\\]"):
        SimConfig(params=(("SIM_BAT_MIN_PCT", 120.0),))


def test_failure_injection_needs_sys_failure_en_then_stops_a_motor():
    rig = Rig("px4")
    rig.takeoff(3.0)
    off = (mav.MAV_CMD_INJECT_FAILURE, mav.FAILURE_UNIT_SYSTEM_MOTOR, mav.FAILURE_TYPE_OFF, 2)
    assert rig.cmd(*off) == mav.MAV_RESULT_DENIED
    assert rig.sim.fleet.motor_health[0].tolist() == [1.0] * 4
    rig.ap.params.set(0, "SYS_FAILURE_EN", 1)
    flow = (mav.MAV_CMD_INJECT_FAILURE, mav.FAILURE_UNIT_SENSOR_OPTICAL_FLOW, mav.FAILURE_TYPE_OFF, 0)
    assert rig.cmd(*flow) == mav.MAV_RESULT_UNSUPPORTED
    assert rig.cmd(*off) == mav.MAV_RESULT_ACCEPTED
    assert rig.sim.fleet.motor_health[0].tolist() == [1.0, 0.0, 1.0, 1.0]
    assert any("motor 2 off" in t for t in rig.texts())
    tilts = []
    for _ in range(20):
        rig.run(0.05)
        tilts.append(rig.sim.fleet.tilt()[0])
    # lost control: past PX4's failure-detector angle (60 deg) within 0.7 s (measured 0.67 s)
    assert max(tilts[:15]) > 1.05 and rig.pos[2] > -1.0
    assert Rig("ardupilot").cmd(*off) == mav.MAV_RESULT_UNSUPPORTED


def test_an_injected_sensor_failure_is_reported_unhealthy_and_blocks_arming():
    rig = Rig("px4")
    rig.ap.params.set(0, "SYS_FAILURE_EN", 1)
    baro = mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    inject = lambda kind: rig.cmd(mav.MAV_CMD_INJECT_FAILURE, mav.FAILURE_UNIT_SENSOR_BARO, kind, 0)
    assert rig.ap._msg_sys_status(0).onboard_control_sensors_health & baro
    assert inject(mav.FAILURE_TYPE_OFF) == mav.MAV_RESULT_ACCEPTED
    status = rig.ap._msg_sys_status(0)
    assert status.onboard_control_sensors_present & baro and not status.onboard_control_sensors_health & baro
    assert not status.onboard_control_sensors_health & mav.MAV_SYS_STATUS_PREARM_CHECK
    assert any("baro off" in t for t in rig.texts())
    assert inject(mav.FAILURE_TYPE_OK) == mav.MAV_RESULT_ACCEPTED
    status = rig.ap._msg_sys_status(0)
    assert status.onboard_control_sensors_health & baro and status.onboard_control_sensors_health & mav.MAV_SYS_STATUS_PREARM_CHECK


@pytest.mark.parametrize("persona, expect", [
    ("px4", {11.0: 1.5, 7.5: 1.1, 2.5: 0.7}),         # MPC_Z_V_AUTO_DN, taper ALT1 10 m -> ALT2 5 m, MPC_LAND_SPEED
    ("ardupilot", {11.0: 1.5, 7.5: 0.5, 2.5: 0.5})])  # WPNAV_SPEED_DN above LAND_ALT_LOW 10 m, LAND_SPEED
def test_landing_descends_fast_high_up_and_slow_near_the_ground(persona, expect):
    rig = Rig(persona)
    rig.ap.params.set(0, "MIS_TAKEOFF_ALT" if persona == "px4" else "PILOT_TKOFF_ALT",
                      14.0 if persona == "px4" else 1400.0)
    assert rig.cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    if persona == "ardupilot":
        assert rig.cmd(mav.MAV_CMD_DO_SET_MODE, 1, 4) == mav.MAV_RESULT_ACCEPTED   # GUIDED
    assert rig.cmd(mav.MAV_CMD_NAV_TAKEOFF, *[NAN] * 6, NAN if persona == "px4" else 14.0) == mav.MAV_RESULT_ACCEPTED
    rig.run_until(lambda: not rig.ap.taking_off[0], 30.0)
    rig.run(1.0)
    assert rig.cmd(mav.MAV_CMD_NAV_LAND) == mav.MAV_RESULT_ACCEPTED
    seen = {}
    while rig.ap.armed[0] and rig.sim.fleet.t < 120:
        rig.run(0.1)
        alt = -rig.pos[2]
        for a in expect:
            if a not in seen and alt <= a:
                seen[a] = rig.sim.fleet.vel[0, 2]
    assert seen.keys() == expect.keys()
    for a, v in expect.items():
        assert seen[a] == pytest.approx(v, abs=0.1), (a, seen)


def test_set_message_interval_changes_stream_rate():
    rig = Rig("px4")
    assert rig.cmd(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE, 1e6 / 10) == mav.MAV_RESULT_ACCEPTED
    assert rig.cmd(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_GPS_RAW_INT, -1) == mav.MAV_RESULT_ACCEPTED
    assert rig.cmd(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 99999, 1e5) == mav.MAV_RESULT_UNSUPPORTED
    rig.out.clear()
    for _ in range(250):
        rig.sim.step(1)
        rig.ap.pump_streams(rig.sim.fleet.t)
    kinds = [m.get_type() for _, m in rig.out]
    assert kinds.count("ATTITUDE") in (10, 11) and kinds.count("GPS_RAW_INT") == 0
    assert kinds.count("HEARTBEAT") in (1, 2)
    assert rig.cmd(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == mav.MAV_RESULT_ACCEPTED
    version = [m for _, m in rig.out if m.get_type() == "AUTOPILOT_VERSION"][0]
    assert version.capabilities & mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE


def test_config_errors_name_the_field():
    for kwargs, field in ((dict(count=0), "count"), (dict(persona="x"), "persona"), (dict(base_port=70000), "base_port"),
                          (dict(count=2, spawns_enu=((0, 0, 0),)), "spawns_enu"), (dict(speedup=0.0), "speedup"),
                          (dict(signing_key=b"short"), "signing_key"), (dict(home=(95.0, 0.0, 0.0)), "home")):
        with pytest.raises(ValueError, match=field):
            SimConfig(**kwargs)


def test_rtl_returns_home_and_lands():
    rig = Rig("px4")
    rig.takeoff(3.0)
    rig.run(0.3, stream=lambda r: r.setpoint(pos=(6, -4, -3)))
    assert rig.cmd(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0) == mav.MAV_RESULT_ACCEPTED
    rig.run(6.0, stream=lambda r: r.setpoint(pos=(6, -4, -3)))
    assert np.allclose(rig.pos, (6, -4, -3), atol=0.2)
    rig.feed(mav.MAVLink_param_set_message(1, 1, b"RTL_RETURN_ALT", 5.0, mav.MAV_PARAM_TYPE_REAL32))
    assert rig.cmd(mav.MAV_CMD_NAV_RETURN_TO_LAUNCH) == mav.MAV_RESULT_ACCEPTED
    top = []
    rig.run_until(lambda: top.append(-rig.pos[2]) or rig.ap.mode_name(0) == "AUTO.LAND", 20.0)
    assert max(top) == pytest.approx(5.0, abs=0.2)                    # climbed to RTL_RETURN_ALT first
    rig.run_until(lambda: not rig.ap.armed[0], 20.0)
    assert np.allclose(rig.pos, 0.0, atol=0.2)


def test_set_mode_message_and_command_int():
    rig = Rig("ardupilot")
    rig.out.clear()
    rig.feed(mav.MAVLink_set_mode_message(1, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4))
    assert rig.ap.mode_name(0) == "GUIDED"
    assert [m.result for _, m in rig.out if m.get_type() == "COMMAND_ACK"] == [mav.MAV_RESULT_ACCEPTED]
    rig.feed(mav.MAVLink_set_mode_message(1, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 3))     # AUTO: not emulated
    assert rig.ap.mode_name(0) == "GUIDED" and rig.ap.commands_rejected[0] == 1
    assert rig.cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    rig.out.clear()
    rig.feed(mav.MAVLink_command_int_message(1, 1, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, mav.MAV_CMD_NAV_TAKEOFF, 0, 0,
                                             0, 0, 0, NAN, 0, 0, 2.0))
    assert [m.result for _, m in rig.out if m.get_type() == "COMMAND_ACK"] == [mav.MAV_RESULT_ACCEPTED]
    rig.run_until(lambda: not rig.ap.taking_off[0], 10.0)
    assert rig.pos[2] == pytest.approx(-2.0, abs=0.15)


def test_ardupilot_request_data_stream():
    rig = Rig("ardupilot")
    rig.feed(mav.MAVLink_request_data_stream_message(1, 1, mav.MAV_DATA_STREAM_POSITION, 20, 1))
    rig.feed(mav.MAVLink_request_data_stream_message(1, 1, mav.MAV_DATA_STREAM_EXTRA1, 0, 0))   # stop ATTITUDE
    rig.out.clear()
    for _ in range(250):
        rig.sim.step(1, streams=True)
    kinds = [m.get_type() for _, m in rig.out]
    assert kinds.count("LOCAL_POSITION_NED") in (20, 21) and kinds.count("GLOBAL_POSITION_INT") in (20, 21)
    assert kinds.count("ATTITUDE") == 0


def test_ardupilot_gcs_heartbeat_loss_lands():
    rig = Rig("ardupilot")
    rig.feed(mav.MAVLink_param_set_message(1, 1, b"FS_GCS_ENABLE", 5.0, mav.MAV_PARAM_TYPE_INT8))
    gcs_hb = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
    assert rig.cmd(mav.MAV_CMD_DO_SET_MODE, 1, 4) == mav.MAV_RESULT_ACCEPTED
    assert rig.cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    assert rig.cmd(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, 0, 0, 3.0) == mav.MAV_RESULT_ACCEPTED
    rig.run(6.0, stream=lambda r: r.feed(gcs_hb))
    assert rig.ap.mode_name(0) == "GUIDED"
    rig.out.clear()
    rig.run(5.5)                                                          # FS_GCS_TIMEOUT 5 s
    assert rig.ap.mode_name(0) == "LAND" and any("GCS lost" in t for t in rig.texts())


def test_ardupilot_gcs_failsafe_counts_only_the_heartbeat_of_sysid_mygcs():
    """ArduCopter (GCS_Common.cpp handle_heartbeat) resets its GCS-loss clock only on a heartbeat
    from SYSID_MYGCS (default 255): a second ground station on sysid 254 does not hold FS_GCS off,
    and with SYSID_MYGCS = 254 it does."""
    hb = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
    for mygcs, lands in ((255, True), (254, False)):
        rig = Rig("ardupilot")
        rig.feed(mav.MAVLink_param_set_message(1, 1, b"FS_GCS_ENABLE", 5.0, mav.MAV_PARAM_TYPE_INT8))
        rig.feed(mav.MAVLink_param_set_message(1, 1, b"SYSID_MYGCS", mygcs, mav.MAV_PARAM_TYPE_INT16))
        assert rig.cmd(mav.MAV_CMD_DO_SET_MODE, 1, 4) == mav.MAV_RESULT_ACCEPTED
        assert rig.cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
        assert rig.cmd(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, 0, 0, 3.0) == mav.MAV_RESULT_ACCEPTED
        rig.run(6.0, stream=lambda r: r.feed(hb, src=255))
        rig.run(6.0, stream=lambda r: r.feed(hb, src=254))      # FS_GCS_TIMEOUT 5 s
        assert (rig.ap.mode_name(0) == "LAND") == lands, (mygcs, rig.ap.mode_name(0))


def test_px4_disarms_when_no_takeoff_after_arming():
    rig = Rig("px4")
    assert rig.cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    rig.run(9.5)
    assert rig.ap.armed[0]
    rig.run(1.0)                                                          # COM_DISARM_PRFLT 10 s
    assert not rig.ap.armed[0]


def test_motor_fault_at_sim_time():
    rig = Rig("px4", motor_faults=((0, 3, 6.0, 0.0),))
    rig.takeoff(3.0)
    rig.run_until(lambda: rig.sim.fleet.t >= 6.1, 10.0)
    assert rig.sim.fleet.motor_health[0].tolist() == [1.0, 1.0, 0.0, 1.0]
    assert any("Fault: motor 3" in t for t in rig.texts())
    rig.run(2.0)
    assert rig.pos[2] > -2.0          # a quad on three motors cannot hold its altitude


def test_land_while_moving_touches_down_and_disarms():
    """LAND commanded low and fast: it touches down away from the land point; on the ground it
    must not keep tilting towards that point (that rocked it and the land detector never settled)."""
    rig = Rig("px4")
    rig.takeoff(1.0)
    dash = lambda r: r.setpoint(mask=3527, vel=(4.0, 0, 0))  # noqa: E731
    rig.run(0.3, stream=dash)
    assert rig.cmd(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0) == mav.MAV_RESULT_ACCEPTED
    rig.run(2.0, stream=dash)
    assert rig.sim.fleet.vel[0, 0] > 3.0
    assert rig.cmd(mav.MAV_CMD_NAV_LAND) == mav.MAV_RESULT_ACCEPTED
    rig.run_until(lambda: not rig.ap.armed[0], 12.0)
    assert rig.pos[2] == 0.0


@pytest.mark.parametrize("persona", ["px4", "ardupilot"])
def test_random_messages_never_raise(persona):
    """Seeded fuzz: every handled message type with random fields; handle() must not raise and
    every command still gets exactly one ACK (Rig.cmd asserts it)."""
    rng = np.random.default_rng(7)
    rig = Rig(persona)
    specials = [NAN, math.inf, -math.inf, 0.0, -1.0, 1.0, 21196.0, 1e30, -1e30, 4.0, 6.0]

    def num():
        return float(rng.choice(specials)) if rng.random() < 0.5 else float(rng.normal(0, 1e3))

    cmds = [400, 22, 21, 20, 17, 176, 511, 512, 520, 410, 183, 0, 65535]
    names = [p.name.encode() for p in rig.ap.params.defs] + [b"NOPE", b"", b"\xff\xfe"]
    for _ in range(400):
        kind = rng.integers(0, 6)
        if kind == 0:
            rig.cmd(int(rng.choice(cmds)), *[num() for _ in range(7)])
        elif kind == 1:
            rig.setpoint(mask=int(rng.integers(0, 4096)), pos=(num(), num(), num()), vel=(num(), num(), num()),
                         acc=(num(), num(), num()), yaw=num(), frame=int(rng.choice([1, 7, 8, 9, 0, 21])))
        elif kind == 2:
            rig.feed(mav.MAVLink_param_set_message(1, 1, rng.choice(names), num(), int(rng.integers(0, 11))))
        elif kind == 3:
            rig.feed(mav.MAVLink_set_mode_message(1, int(rng.integers(0, 256)), int(rng.integers(0, 2**32))))
        elif kind == 4:
            rig.feed(mav.MAVLink_request_data_stream_message(1, 1, int(rng.integers(0, 256)),
                                                             int(rng.integers(0, 65536)), int(rng.integers(0, 2))))
        else:
            rig.feed(mav.MAVLink_param_request_read_message(1, 1, rng.choice(names), int(rng.integers(-2, 40))))
        if rng.random() < 0.1:
            rig.sim.step(5, streams=True)
    assert np.all(np.isfinite(rig.sim.fleet.pos))


def test_switching_off_a_message_it_never_sends_is_accepted():
    # a ground station trims PX4's onboard streams (HIGHRES_IMU, ODOMETRY) on every vehicle
    rig = Rig("px4")
    assert rig.cmd(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_HIGHRES_IMU, -1) == mav.MAV_RESULT_ACCEPTED
    assert rig.cmd(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_HIGHRES_IMU, 1e5) == mav.MAV_RESULT_UNSUPPORTED
    assert rig.cmd(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 99999, -1) == mav.MAV_RESULT_UNSUPPORTED
