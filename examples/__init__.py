"""The robot-cell pipelines that consume raxel, end to end on simulated images (``raxel example``).

One module per pipeline - :mod:`examples.wire_insertion`, :mod:`examples.live_line`,
:mod:`examples.harness_grasp` - each with ``run(seed, ...)`` (simulate and solve: pure
computation), ``report(result)`` (errors against the truth), ``table(report)`` (printed lines)
and ``write_overlay(result, path)`` (PNG); the simulated scenes are in :mod:`examples.scenes`.
This package sits above the libraries (imports ``triangulate`` and ``rigs``); only ``cli`` imports
its ``commands``.
"""
