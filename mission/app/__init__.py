"""The application: the `formation` command and what it runs flights with (the control loop,
MAVLink flights over `bridge`, the in-process fleet, spawned sim-vehicle processes, replay, sweeps,
reports and plots), on the method in `mission.method`."""
