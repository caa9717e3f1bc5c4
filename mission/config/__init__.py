"""Scenario configuration (the seam between the YAML files and the coordinator), in three modules:
``types`` (the frozen dataclasses and ConfigError), ``validate`` (a generic checker of YAML
values against the dataclasses' fields, and the scenario's own checks: ``parse_scenario``) and
``load`` (reading the YAML file, dotted-path overrides: ``load_scenario``).

ENU metres, seconds, radians everywhere. The loader validates every field and raises ConfigError
with one line "<file>: <field.path>: <problem> (got <value>)".

Schema (required: vehicles.count, formation.shape, target; everything else has a default):

    name: triangle                 # default: the file name without .yaml
    method: apf-cd                 # apf-cd | leader-follower | virtual-structure | behavior
                                   # (mission.method.registry.METHODS)
    param_set: tuned               # tuned | paper: defaults for field / constraints / limits / dt
    vehicles:
      count: 3                     # 1 .. 10000
      spawn: [[0, 4, 0], ...]      # (count, 3) start positions; or instead
      anchor: [0, 0, 0]            # spawn = anchor + slot offsets (default anchor: origin)
    formation:
      shape: triangle              # triangle (3) | line | grid | polygon | circle | explicit
      spacing: 4.0                 # m: side (triangle legs, polygon), pitch (line, grid)
      offsets: [[x, y, z], ...]    # explicit only; re-centred on their centroid
      edges: auto-rigid            # auto-rigid | all-pairs | explicit
      explicit_edges: [[0, 1], ...]   # edges: explicit only
    target: [30, 30, 30]           # the formation centroid's goal; goal_i = target + offset_i
    obstacles:                     # ellipsoid {center, radii} | cylinder {center (base), radius,
      - {type: ellipsoid, center: [15, 15, 0], radii: [5, 5, 30]}     # height} | hemisphere
      - {type: hemisphere, center: [x, y, 0], radius: 6, velocity: [0.5, 0, 0]}  # {center, radius}
      - {type: cylinder, radius: 2, height: 30, waypoints: [[t, x, y, z], ...]}  # replaces center
    field: {eps, kp, m, k, eta, ko, d_l, k_s, inside_gain, vertical_gain, vertical_margin,
            vortex_gain, stall_speed, stall_time, separation_gain}
    constraints: {enabled, ks, kd}
    limits: {max_speed, tilt_max, accel_z_min, accel_z_max, min_separation, drag, jerk_max,
             vehicle_drag: auto}   # 1/s the tilt budget pays at speed; auto: what the vehicles publish
    rate_hz: 50, dt: 0.01, duration: 40, goal_tolerance: 0.5, seed: 0
    sim: {persona: px4 | ardupilot, base_port, vehicles_per_process, wind, gust_std, gust_length, airframe_spread, gps_noise,
          home: [lat deg, lon deg, alt m],
          airframe: auto | px4-sih | arducopter-sitl | ideal}   # auto: the persona's calibrated model
    origin: [lat deg, lon deg, alt m]   # the ENU frame's origin (default: sim.home if written,
                                        # else `fly` takes the first vehicle's HOME_POSITION)
    failsafe: {battery_low: 0.2, failure_tilt: 1.05, failure_descent: 4.5, failure_time: 0.3,
               coordinator_lost: land | hold, separation_guard: 0.5}
    geofence: {enabled: false, max_altitude: 120, max_distance: 1000, polygon: [[x, y], ...],
               action: hold | land}
    security: {signing_key: <64 hex chars>}  or  {key_file: path/to/key.hex}   # never printed

Param-section keys are the dataclass field names without the unit suffix (see
validate._yaml_name). Beyond types and ranges the loader checks the geometry (with the geometry
modules, mission.method.obstacles and mission.method.geofence): slots and spawn points at least
limits.min_separation apart, no spawn point inside an obstacle, no goal inside a static one, and
that the edge set can be built (auto-rigid passes the formation module's rigidity check), and
that every start slot, goal and obstacle lies within geofence.max_distance (horizontally) and
geofence.max_altitude of the origin, whether or not the fence is enabled.
"""
