"""Tools around the stack, not part of it: benchmarks, recording, training, evaluation.

The runtime packages (planning, control, perception, sim, deploy) import nothing from here;
the command line (``polyhop bench ...``, ``record``, ``perception train``, ``sim characterize``)
does. See docs/architecture.md.
"""
