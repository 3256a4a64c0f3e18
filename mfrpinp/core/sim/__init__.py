"""The simulated robot: a true skid-steer plant, a teleop driver and faulty sensors (DESIGN §5).

Pure core code (no I/O, no bus, no torch). :func:`simulate` is the entry point; the modules
``plant``, ``teleop`` and ``sensors`` hold the pieces for tests and experiments.
"""

from mfrpinp.core.sim.simulate import simulate

__all__ = ["simulate"]
