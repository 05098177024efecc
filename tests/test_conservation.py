"""Symmetric pair forces conserve momentum exactly; XSPH and LES do not change that."""

import jax
import numpy as np
import pytest

from jaxsph.integrate import rollout
from jaxsph.scenes import fluid_blob
from jaxsph.state import Physics


@pytest.mark.parametrize(
    "physics",
    [
        Physics(viscosity="pi", visc_pairs="all", les=True, xsph=True, gravity=False),
        Physics(viscosity="morris", les=True, xsph=True, gravity=False),
        Physics(viscosity="none", artificial=True, xsph=False, les=False, gravity=False),
    ],
    ids=["pi-les-xsph", "morris-les", "artificial"],
)
def test_total_momentum_is_conserved_without_walls_or_gravity(physics):
    sc = fluid_blob(n=10, physics=physics, params=dict(nu=1e-3, cs=0.2, alpha=0.5))
    p0 = np.asarray(sc.state.velocity).sum(axis=0) * sc.config.mass
    f = jax.jit(rollout, static_argnames=("config", "n_blocks", "observe", "remat"))
    st, _, flags = f(sc.config, sc.params, sc.state, sc.walls, n_blocks=20, remat=False)
    assert int(flags) == 0
    p1 = np.asarray(st.velocity).sum(axis=0) * sc.config.mass
    moved = np.abs(np.asarray(st.velocity) - np.asarray(sc.state.velocity)).max()
    assert moved > 1e-3  # forces acted
    scale = sc.config.mass * np.abs(np.asarray(sc.state.velocity)).sum()
    assert np.abs(p1 - p0).max() < 1e-12 * scale
