"""The synthetic city: a procedural city and a drive through it, written in the real formats.

``simulate(out_dir, length_m, seed, profile, **options)`` writes a city folder (``city.yaml``,
ALS tiles with their index, a ROS1 bag, a SPAN-CPT file, and ``truth/``); ``agloc synth`` is
its command line. Modules: ``scene`` (the city mesh), ``trajectory`` (route, speed profile, true
motion), ``als``, ``mls``, ``imu``, ``gnss``, ``camera`` (the sensors), ``writer`` (file
formats), ``truth`` (the truth folder), ``simulation`` (the entry point).
"""

from __future__ import annotations

from agloc.synthetic.simulation import SimulationSummary, simulate

__all__ = ["SimulationSummary", "simulate"]
