"""hqm-twin: the twin package.

Core modules (numpy and the standard library only; no zenoh, mcap, rerun, libsumo, no
clock, no global RNG): ``messages``, ``hqm``, ``trainer``, ``policy``, ``core``, ``_kernel``.
Adapters around the core live beside them: ``bus`` (zenoh wiring), ``service`` (the live
twin), ``run`` (``hqm run``), ``viewer`` (rerun), and ``cli`` (the one command on top).
"""

__version__ = "0.1.0"
