"""Capture on a real rig: the browser pattern player (``raxel show``), the cameras and the capture commands.

Hardware and capture are not calibration: this package may use ``rigs`` and ``patterns``, and
nothing below it imports it (docs/ARCHITECTURE.md). Hardware and heavy libraries are imported
inside the functions that use them, so that ``raxel --help`` loads none of them.
"""
