"""The cell list finds exactly the brute-force neighbours, and overflow is never silent."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from jaxsph.driver import simulate
from jaxsph.neighbors import (
    CELL_OVERFLOW,
    NEIGHBOR_OVERFLOW,
    brute_force,
    build_table,
    make_grid,
    suggest_capacity,
)
from jaxsph.scenes import dam_break


def _table_sets(tab, n):
    idx, mask = np.asarray(tab.index), np.asarray(tab.mask)
    return [set(idx[i][mask[i]].tolist()) for i in range(n)]


@pytest.mark.parametrize("dim,seed", [(2, 0), (2, 1), (3, 2)])
def test_cell_list_equals_brute_force(dim, seed):
    rng = np.random.default_rng(seed)
    n_q = 300
    pts = rng.uniform(0, 1, (n_q, dim))
    # A crowded clump and a line of "wall" points, plus points outside the grid.
    clump = 0.5 + 0.01 * rng.standard_normal((60, dim))
    wall = np.zeros((80, dim))
    wall[:, 0] = np.linspace(0, 1, 80)
    outside = rng.uniform(1.2, 1.5, (10, dim))
    allp = np.concatenate([pts, clump, wall, outside])
    r_cut = 0.09
    grid = make_grid([0.0] * dim, [1.0] * dim, r_cut)
    cell_cap, k_cap = suggest_capacity(allp, n_q + 60, grid=grid, r_cut=r_cut, margin=1.0)
    tab = build_table(
        jnp.asarray(allp), n_q + 60, grid=grid, r_cut=r_cut, cell_cap=cell_cap, k_cap=k_cap
    )
    assert int(tab.flags) == 0
    assert _table_sets(tab, n_q + 60) == brute_force(allp, n_q + 60, r_cut)


def test_overflow_is_flagged():
    rng = np.random.default_rng(3)
    pts = 0.5 + 0.01 * rng.standard_normal((100, 2))
    grid = make_grid([0.0, 0.0], [1.0, 1.0], 0.1)
    tab = build_table(jnp.asarray(pts), 100, grid=grid, r_cut=0.1, cell_cap=16, k_cap=200)
    assert int(tab.flags) & CELL_OVERFLOW
    tab = build_table(jnp.asarray(pts), 100, grid=grid, r_cut=0.1, cell_cap=128, k_cap=20)
    assert int(tab.flags) & NEIGHBOR_OVERFLOW
    assert not int(tab.flags) & CELL_OVERFLOW
    assert int(np.max(tab.count)) == 99  # the true count is reported, not the capped one


def test_driver_grows_capacity_and_matches_a_roomy_run():
    scene = dam_break(nx=6, precision="float64", dt=2e-4)
    roomy = simulate(scene, t_end=0.02, save_every=0.01)
    tight = dataclasses.replace(scene, config=scene.config.replace(k_cap=8, cell_cap=6))
    res = simulate(tight, t_end=0.02, save_every=0.01)
    assert any("capacity" in m for m in res.log)
    assert res.scene.config.k_cap > 8 and res.scene.config.cell_cap > 6
    np.testing.assert_allclose(res.state.position, roomy.state.position, atol=1e-12)
