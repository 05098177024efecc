"""jaxsph: differentiable weakly compressible SPH with a Smagorinsky sub-kernel model.

Ikenaga & Nakayama (2009): cubic-spline kernel, Tait EOS, predictor-corrector,
Monaghan-Kajtar wall particles, XSPH, and nu_t = C_S^2 (4h)^2 |S|.
"""

from jaxsph.integrate import pc_step, rollout, stable_dt
from jaxsph.neighbors import Table, build_table
from jaxsph.physics import pressure, rates
from jaxsph.scenes import Scene, dam_break, hydrostatic
from jaxsph.state import Config, Params, Physics, State, preset

__version__ = "0.1.0"

__all__ = [
    "Config",
    "Params",
    "Physics",
    "Scene",
    "State",
    "Table",
    "build_table",
    "dam_break",
    "hydrostatic",
    "pc_step",
    "pressure",
    "preset",
    "rates",
    "rollout",
    "stable_dt",
]
