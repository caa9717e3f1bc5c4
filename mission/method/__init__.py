"""The method: 3D-APF field, constraint dynamics, formation graphs, the coordinator and the
baselines it is compared with, their reference limits and compiled kernels, obstacle and geofence
geometry, assembly planning, the separation guard and the flight metrics. Nothing here talks to a
vehicle; `mission.app` runs flights with it."""
