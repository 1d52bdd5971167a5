"""hairsim engine: numpy + numba only (no server, browser or recording imports).

Import the parts from their modules: sim.scene, sim.builder, sim.simulation, sim.frame.
"""

import os

# With the other core busy, OpenMP's default spin-waiting makes parallel kernels slower
# than serial ones; passive waiting keeps them honest on a shared 2-core machine.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__all__: list[str] = []
