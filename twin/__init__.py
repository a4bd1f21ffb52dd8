"""The pure core: messages, HQM dynamics, the trainer, the headway policy and the one loop.

numpy, numba and the standard library only: no zenoh, mcap, rerun or libsumo, no clock, no
global RNG, and nothing of ours outside this package (``tests/test_layers.py`` checks it).
Modules: ``errors``, ``messages``, ``hqm``, ``_kernel``, ``trainer``, ``policy``, ``core``.
"""
