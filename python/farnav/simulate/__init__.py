"""ARGON-like far range image sequences: scenario TOML in, sequence directory out.

A scenario (:class:`Scenario`, loaded from TOML) is rendered into the sequence format of
``shared/spec/sequence-format.md`` with the truth, from a PRISMA-like chaser orbit, a relative
orbit of the target, the chaser's attitude, Hipparcos stars at their apparent (aberrated)
directions, the VBS camera and a detector model. The same TOML and seed give the same bytes.
"""

from .engine import SequenceSimulator, World, build_camera, simulate
from .scenario import (PRESET_NAMES, Scenario, describe_presets, dumps_scenario, load_scenario,
                       override, preset_scenario, replace, save_scenario)

__all__ = [
    "PRESET_NAMES", "Scenario", "SequenceSimulator", "World", "build_camera", "describe_presets",
    "dumps_scenario", "load_scenario", "override", "preset_scenario", "replace", "save_scenario",
    "simulate",
]
