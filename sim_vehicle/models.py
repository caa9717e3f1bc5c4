"""Vehicle models: an airframe, the controller's gains and the estimator's error, by name.

`sim-vehicle --airframe NAME` picks one; without it each persona flies the model calibrated on its
real SITL (Persona.default_airframe), measured with tests/data/record_sitl_traces.py:

- `px4-sih`: PX4 SIH's quad X (SIH_* parameters: 1 kg, 5 N per rotor, 0.2 m arms, SIH_KDV 1 N s/m
  linear drag, 0.05 s rotor lag) under stock mc_pos_control gains (MPC_XY_P 0.95, MPC_XY_VEL_*_ACC
  1.8 / 0.4 / 0.2, MPC_Z_P 1, MPC_Z_VEL_*_ACC 4 / 2 / 0) with no drag feed-forward, and EKF2's
  position error (GNSS noise through the filter: the estimate wanders tenths of a metre in hover).
- `arducopter-sitl`: ArduCopter SITL's built-in `+` quad under its position controller, which first
  shapes the target into a jerk- and acceleration-limited path (PSC_JERK_XY, WPNAV_ACCEL; the sqrt
  controller's linear zone) and tracks that with PSC_POSXY_P 1 / PSC_VELXY_P 2, I 1, with velocity
  and acceleration feed-forward along the shaped path.
- `ideal`: the stiff, drag-compensating tuning this simulator had before (a 2 m step rises in
  0.84 s without overshoot, hover within millimetres): for testing the coordinator on vehicles that
  do what they are told.
"""
from __future__ import annotations

from dataclasses import dataclass

from sim_vehicle.airframe import DEFAULT_AIRFRAME, Airframe
from sim_vehicle.controller import ControllerGains
from sim_vehicle.params import ParamDef
from sim_vehicle.personas import Persona
from sim_vehicle.physics import EstimatorError


@dataclass(frozen=True)
class VehicleModel:
    airframe: Airframe
    gains: ControllerGains
    estimator: EstimatorError = EstimatorError()
    # Persona parameters this model starts with instead of the autopilot's defaults, by the
    # persona's SI key (Persona.si_map) and in SI units; `--param` still overrides them.
    param_defaults: tuple[tuple[str, float], ...] = ()
    # Parameters the model adds to the persona's table (or whose default it sets, by name),
    # describing the airframe as the real SITL publishes it (PX4 SIH's SYS_AUTOSTART and SIH_*):
    # read by ground stations, not flown from.
    airframe_params: tuple[ParamDef, ...] = ()


# The tilt limit it always flew with (20 degrees, the stock defaults are PX4's 45 and ArduCopter's 30).
IDEAL = VehicleModel(DEFAULT_AIRFRAME, ControllerGains(), param_defaults=(("tilt_max", 0.3490658503988659),))

PX4_SIH = VehicleModel(
    Airframe(mass_kg=1.0, inertia_kgm2=(0.025, 0.025, 0.030),   # SIH_MASS, SIH_IXX/IYY/IZZ
             arm_length_m=0.2 * 2 ** 0.5,                        # SIH_L_ROLL / SIH_L_PITCH 0.2 m per axis
             max_thrust_per_motor_n=5.0,                         # SIH_T_MAX
             torque_per_thrust_m=0.1 / 5.0,                      # SIH_Q_MAX / SIH_T_MAX
             motor_time_constant_s=0.05,                         # SIH_T_TAU
             drag_coeff_n_s_per_m=(1.0, 1.0, 1.0)),              # SIH_KDV
    ControllerGains(pos_p_xy=0.95, pos_p_z=1.0, vel_p_xy=1.8, vel_i_xy=0.4, vel_d_xy=0.2,
                    vel_p_z=4.0, vel_i_z=2.0, vel_d_z=0.0, drag_ff=0.0,
                    att_p=(6.5, 6.5, 2.8), rate_max=(3.84, 3.84, 3.49),
                    thrust_min=0.12, thrust_max=1.0),
    EstimatorError(horiz_std_m=0.2, vert_std_m=0.05, time_constant_s=3.0),
    # what `formation fly` reads on PX4 SIH to feed its drag forward (bridge.autopilots.px4)
    airframe_params=(ParamDef("SYS_AUTOSTART", "i", 10040.0, 0.0, 9999999.0, "", "airframe: sihsim_quadx (read only here)"),
                     ParamDef("SIH_MASS", "f", 1.0, 0.1, 50.0, "kg", "vehicle mass (SIH; read only here)"),
                     ParamDef("SIH_KDV", "f", 1.0, 0.0, 10.0, "N/(m/s)", "first-order drag (SIH; read only here)")),
)

ARDUCOPTER_SITL = VehicleModel(
    DEFAULT_AIRFRAME,
    # The path's limits are ArduCopter's: WPNAV_ACCEL 2.5 m/s^2, PSC_JERK_XY 5 m/s^3, PSC_JERK_Z
    # 5 m/s^3; vertically 2.5 m/s^2, fitted to the measured up/down steps (GUIDED's path is limited
    # by WPNAV_ACCEL_Z, 1 m/s^2 at its default, mode_guided.cpp: a 2 m step does not tell the two
    # apart within the jerk limit; the triangle's long climb does). PSC_VELXY_P 2 and PSC_VELZ_P 5 are
    # its own; the rest is fitted to the measured steps, as this cascade is not its structure (its
    # PIDs differentiate the filtered error, its vertical integrator sits in an acceleration loop,
    # its attitude targets are shaped by ATC_INPUT_TC): with PSC_POSXY_P 1, PSC_VELXY_I 1 and D 0.25
    # as given, a 2 m step here overshoots 8.5 % and settles in 4.8 s (real: 6 %, 6.4 s); position
    # P 0.6 / 0.8 and velocity I 0.5, D 0.18 give 5 % and 5.4 s.
    ControllerGains(pos_p_xy=0.6, pos_p_z=0.8, vel_p_xy=2.0, vel_i_xy=0.5, vel_d_xy=0.18, vel_p_z=5.0,
                    vel_i_z=0.0, drag_ff=0.0,
                    shape_acc_xy=2.5, shape_jerk_xy=5.0, shape_acc_z=2.5, shape_jerk_z=5.0),
    # EKF3 on SITL's GPS: millimetres of wander in hover (3.7 cm at most measured)
    EstimatorError(horiz_std_m=0.004, vert_std_m=0.003, time_constant_s=1.0),
)

MODELS: dict[str, VehicleModel] = {"px4-sih": PX4_SIH, "arducopter-sitl": ARDUCOPTER_SITL, "ideal": IDEAL}


def persona_model(persona: Persona, airframe: str | None = None) -> VehicleModel:
    """The named model, or with None (or "auto") the one calibrated on the persona's real SITL."""
    return model(persona.default_airframe if airframe in (None, "auto") else airframe)


def start_value(persona: Persona, m: VehicleModel, key: str) -> float:
    """The SI value (Persona.si_map key) a vehicle of model m starts with: the model's own default,
    else the persona's parameter default."""
    given = dict(m.param_defaults)
    if key in given:
        return given[key]
    name, factor = persona.si_map[key]
    return next(d.default for d in persona.params if d.name == name) * factor


def model(name: str) -> VehicleModel:
    try:
        return MODELS[name]
    except KeyError:
        raise ValueError(f"airframe must be one of {', '.join(MODELS)}, got {name!r}") from None
