"""MAVLink links between the coordinator and the vehicles (and what every package shares).

Imported first by `mission` and `sim_vehicle` too, for one setting that must precede numpy:
OpenBLAS's own threads. Our matrices are small (a constraint solve, a rigidity check), and with
another CPU-bound process on the machine OpenBLAS's spinning threads made them 7x slower (the
100-drone coordinator run of the equivalence test: 9.7 s of CPU instead of 1.4 s beside one busy
loop). A user's own OPENBLAS_NUM_THREADS is kept.
"""
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
