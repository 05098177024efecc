"""jaxsph: differentiable weakly compressible SPH with a Smagorinsky sub-kernel model.

Ikenaga & Nakayama (2009): cubic-spline kernel, Tait EOS, predictor-corrector,
Monaghan-Kajtar wall particles, XSPH, and nu_t = C_S^2 (4h)^2 |S|.

A run in five lines::

    import jaxsph
    scene = jaxsph.dam_break(nx=10, model="les")
    res = jaxsph.simulate(scene, t_end=0.3, save_every=0.02)   # a RunResult
    res.front_t, res.front_x                                   # the surge front (s, m)
    run = jaxsph.read("run.h5")                                # a file of `jaxsph run`
    scene = jaxsph.load_case("dam_break_2d.toml").scene()      # a case file (TOML)
"""

from jaxsph.casefile import CaseError
from jaxsph.casefile import load as load_case
from jaxsph.driver import Restart, RunResult, SimulationError, simulate
from jaxsph.integrate import advance, pc_step, rollout, stable_dt
from jaxsph.io import Run, Writer, read
from jaxsph.neighbors import Overflow, Table, build_table
from jaxsph.physics import pressure, rates
from jaxsph.scenes import SCENES, Scene, dam_break, hydrostatic
from jaxsph.scenes.base import shard
from jaxsph.state import Config, Params, Physics, State, preset

__version__ = "0.1.0"

__all__ = [
    "SCENES",
    "CaseError",
    "Config",
    "Overflow",
    "Params",
    "Physics",
    "Restart",
    "Run",
    "RunResult",
    "Scene",
    "SimulationError",
    "State",
    "Table",
    "Writer",
    "advance",
    "build_table",
    "dam_break",
    "hydrostatic",
    "load_case",
    "pc_step",
    "pressure",
    "preset",
    "rates",
    "read",
    "rollout",
    "shard",
    "simulate",
    "stable_dt",
]
