"""What every package shares: the types and conventions that cross package boundaries.

Numpy and the standard library only, so every package may import it: `fleet` (FleetState,
FleetSetpoint, the Fleet protocol), `controller` (the Controller protocol), `frames` (ENU/NED,
geodetic), `constants` (PX4's port layout, SITL home and custom_mode packing), `feedforward`
(a setpoint carried along its feed-forward). Otherwise imports go one way: mission -> bridge;
sim_vehicle imports neither (it is the other end of the wire).

Imported first by `bridge`, `mission` and `sim_vehicle` (and the tests), for one setting that must
precede numpy: OpenBLAS's own threads. Our matrices are small (a constraint solve, a rigidity
check), and with another CPU-bound process on the machine OpenBLAS's spinning threads made them
7x slower (the 100-drone coordinator run of the equivalence test: 9.7 s of CPU instead of 1.4 s
beside one busy loop). A user's own OPENBLAS_NUM_THREADS is kept.
"""
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
