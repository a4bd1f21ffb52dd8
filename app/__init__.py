"""hqm-twin: an event-logged streaming digital twin of a mixed-autonomy highway bottleneck.

The one import package of the distribution. Its modules here are the application layer
(the ``hqm`` command, ``hqm run``, the router, the sweep and the report: the only code that
imports everything); its sub-packages are the layers below it:

- :mod:`hqm_twin.twin` -- the pure core (numpy, numba and the standard library only);
- :mod:`hqm_twin.bus` -- the zenoh adapter and the live twin service;
- :mod:`hqm_twin.publishers`, :mod:`hqm_twin.recorder`, :mod:`hqm_twin.replay`,
  :mod:`hqm_twin.viewer` -- the adapters, importing each other only along the data flow.
"""

__version__ = "0.1.0"
