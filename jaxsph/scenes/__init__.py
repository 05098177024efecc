"""Scenes: functions that build a ready-to-run (config, params, state, walls)."""

from jaxsph.scenes.analytic import fluid_blob, taylor_green
from jaxsph.scenes.base import Scene
from jaxsph.scenes.dam_break import KOSHIZUKA_L, dam_break, hydrostatic

SCENES = {"dam-break": dam_break, "hydrostatic": hydrostatic}

__all__ = [
    "KOSHIZUKA_L",
    "SCENES",
    "Scene",
    "dam_break",
    "fluid_blob",
    "hydrostatic",
    "taylor_green",
]
