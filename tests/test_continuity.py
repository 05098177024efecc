"""Physics.continuity = 'xsph' makes drho/dt the rate of change of the kernel-summed
density of particles that move with their XSPH velocity; the paper's continuity (the
particle velocity) does not, which is how XSPH water can lose volume at rho0."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from jaxsph.integrate import neighbor_table
from jaxsph.physics import partners, rates
from jaxsph.scenes import dam_break
from jaxsph.state import Physics


def _summed(scene, x):
    """sum_b m W_ab over each fluid particle's partners (fluid, ghosts, walls) at x,
    without its own W(0), which does not move."""
    s = scene.state._replace(position=jnp.asarray(x))
    p = partners(scene.config, s, scene.walls, neighbor_table(scene.config, s, scene.walls))
    return scene.config.mass * np.asarray(jnp.sum(jnp.where(p.pairs.valid, p.pairs.w, 0.0), 1))


@pytest.mark.parametrize("continuity", ["particle", "xsph"])
def test_density_rate_against_the_summed_density_moved_at_the_xsph_velocity(continuity):
    """A jittered column with a swirl and particle-scale noise in its velocity (float64,
    next to the mirror walls): the central difference of sum_b m W_ab over
    +-tau dx/dt equals drho/dt with 'xsph' to 1e-6 of its scale; with 'particle' it
    misses by the XSPH part, here more than 10 % of that scale."""
    sc = dam_break(nx=6, precision="float64", physics_overrides={"continuity": continuity})
    rng = np.random.default_rng(3)
    x = np.asarray(sc.state.position) + 0.1 * sc.config.dx * rng.uniform(
        -1, 1, (sc.config.n_fluid, 2)
    )
    swirl = np.stack([-(x[:, 1] - 0.15), x[:, 0] - 0.07], axis=1)
    v = 2.0 * swirl + 0.3 * rng.normal(size=x.shape)
    state = sc.state._replace(position=jnp.asarray(x), velocity=jnp.asarray(v))
    sc = dataclasses.replace(sc, state=state)
    r = rates(sc.config, sc.params, state, sc.walls, neighbor_table(sc.config, state, sc.walls))
    tau = 1e-7
    moved = np.asarray(r.position)
    fd = (_summed(sc, x + tau * moved) - _summed(sc, x - tau * moved)) / (2 * tau)
    drho = np.asarray(r.density)
    scale = np.max(np.abs(fd))
    miss = np.max(np.abs(drho - fd)) / scale
    if continuity == "xsph":
        assert miss < 1e-6
    else:
        assert miss > 0.1


def test_xsph_continuity_needs_xsph():
    with pytest.raises(ValueError, match="needs xsph"):
        Physics(xsph=False, continuity="xsph")


@pytest.mark.slow
def test_dam_break_water_keeps_its_volume_for_10_s_with_xsph_continuity():
    """2D `les`, nx = 10, float32, to 10 s: with continuity 'xsph' the settled water's
    mean height is within 2 % of the same particles' lying flat (0.998 measured); with
    the paper's continuity it ends 13 % low (0.870) while its density stays at rho0."""
    from jaxsph.driver import simulate
    from jaxsph.stability import flat_ratio

    sc = dam_break(nx=10, physics_overrides={"continuity": "xsph"})
    res = simulate(sc, t_end=10.0, save_every=5.0, keep_frames=True)
    assert abs(flat_ratio(sc.config, sc.meta, res.frames[-1]) - 1.0) < 0.02
