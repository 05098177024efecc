"""Ensembles of jittered realisations: replication, the vmapped run, its sharding."""

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import run_on_two_host_devices

from calibrate.front import Observer, residual_height
from jaxsph.ensemble import MAX_DISPLACEMENT, mean_std, replicate, run_ensemble
from jaxsph.integrate import rollout
from jaxsph.scenes import dam_break, hydrostatic

OBS = Observer(height=True)
N_BLOCKS = 12


def _scene():
    return dam_break(nx=6, dt=2e-4, precision="float64")


def test_replicas_differ_by_a_bounded_seeded_displacement():
    sc = _scene()
    dx = sc.config.dx
    a = replicate(sc, members=4, jitter=0.1, seed=3)
    b = replicate(sc, members=4, jitter=0.1, seed=3)
    c = replicate(sc, members=4, jitter=0.1, seed=4)
    d = np.asarray(a.position) - np.asarray(sc.state.position)[None]
    assert a.position.shape == (4,) + sc.state.position.shape
    assert np.abs(d).max() <= 0.1 * dx and np.abs(d).max() > 0.09 * dx  # uniform on +-0.1 dx
    assert np.array_equal(np.asarray(a.position), np.asarray(b.position))  # common numbers
    assert not np.allclose(np.asarray(a.position), np.asarray(c.position))
    assert np.array_equal(np.asarray(a.velocity[2]), np.asarray(sc.state.velocity))
    # Clipped into each particle's own lattice cell: never outside the fluid region.
    big = replicate(sc, members=2, jitter=3.0, seed=0, distribution="normal")
    x0 = np.asarray(sc.state.position)
    assert np.abs(np.asarray(big.position) - x0).max() <= MAX_DISPLACEMENT * dx + 1e-15
    assert (
        np.asarray(big.position)[..., 0].min() > 0
        and np.asarray(big.position).max() < 2 * sc.meta["L"]
    )
    with pytest.raises(ValueError, match="members"):
        replicate(sc, members=0, jitter=0.1, seed=0)


def test_unjittered_members_equal_the_single_run():
    sc = _scene()
    _, (xf, hf), _ = rollout(sc.config, sc.params, sc.state, sc.walls, n_blocks=N_BLOCKS,
                             observe=OBS, remat=True)  # fmt: skip
    run = run_ensemble(sc, replicate(sc, members=4, jitter=0.0, seed=0), n_blocks=N_BLOCKS,
                       observe=OBS)  # fmt: skip
    front, height = run.observations
    assert front.shape == (4, N_BLOCKS + 1) and not run.flags.any()
    for m in range(4):
        np.testing.assert_allclose(front[m, 1:], np.asarray(xf), rtol=0, atol=1e-12)
        np.testing.assert_allclose(height[m, 1:], np.asarray(hf), rtol=0, atol=1e-12)
    # The initial face with the lattice behind it (front.soft_max): 0.1565 dx behind L.
    assert front[0, 0] == pytest.approx(
        sc.meta["L"] - 0.1565 * sc.config.dx, abs=1e-3 * sc.config.dx
    )
    assert run.t[-1] == pytest.approx(N_BLOCKS * sc.config.dt * sc.config.rebuild_every)


def test_spread_grows_with_the_jitter_and_vanishes_without_it():
    sc = _scene()
    spread = {}
    for jitter in (0.0, 0.01, 0.1):
        run = run_ensemble(sc, replicate(sc, members=4, jitter=jitter, seed=1),
                           n_blocks=N_BLOCKS, observe=OBS)  # fmt: skip
        spread[jitter] = mean_std(run.observations[0])[1][-1]
    assert spread[0.0] == 0.0
    assert 0 < spread[0.01] < spread[0.1]
    # Still linear at this early time: ten times the jitter, about ten times the spread.
    assert 3 < spread[0.1] / spread[0.01] < 30


def test_height_of_a_still_column_is_its_depth():
    sc = hydrostatic(nx=6, precision="float64")
    depth, dx = sc.meta["H0"], sc.config.dx
    h = float(residual_height(sc.config, sc.state))
    assert abs(h - depth) < dx
    # Level top row, a lattice below: the Boltzmann mean lies dx e^-2 / (1 - e^-2) under it.
    assert h == pytest.approx(depth - 0.1565 * dx, abs=1e-3 * dx)


@pytest.mark.slow
def test_batched_params_run_one_value_per_member():
    sc = _scene()
    states = replicate(sc, members=2, jitter=0.0, seed=0)
    p = sc.params._replace(cs=jnp.asarray([0.0, 0.3]))
    p = p._replace(**{k: jnp.broadcast_to(v, (2,)) for k, v in p._asdict().items() if k != "cs"})
    run = run_ensemble(sc, states, n_blocks=N_BLOCKS, observe=OBS, params=p, batched_params=True)
    for m, cs in enumerate((0.0, 0.3)):
        _, (xf, _), _ = rollout(sc.config, sc.params.replace(cs=cs), sc.state, sc.walls,
                                n_blocks=N_BLOCKS, observe=OBS, remat=True)  # fmt: skip
        np.testing.assert_allclose(run.observations[0][m, 1:], np.asarray(xf), atol=1e-12)


SCRIPT = r"""
import os
os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
from calibrate.front import Observer
from jaxsph.ensemble import _compiled, member_mesh, replicate, run_ensemble
from jaxsph.scenes import dam_break
assert len(jax.devices()) == 2 and member_mesh(4) is not None and member_mesh(3) is None
sc = dam_break(nx=6, precision="float64", dt=2e-4)
obs = Observer(height=True)
states = replicate(sc, members=4, jitter=0.05, seed=2)
a = run_ensemble(sc, states, n_blocks=12, observe=obs)
b = run_ensemble(sc, states, n_blocks=12, observe=obs, shard=False)
assert not a.flags.any()
for x, y in zip(a.observations, b.observations):
    assert np.abs(x - y).max() < 1e-12
assert np.std(a.observations[0][:, -1]) > 0
out, _ = _compiled(sc.config, sc.params, states, sc.walls, n_blocks=12, observe=obs)
assert len(out[0].sharding.device_set) == 2  # the members ran on both devices
# The members' flags reduced inside the compiled call, as the likelihood's gradient
# does: an OR over members split across the devices.
from jaxsph.ensemble import any_flags, ensemble_rollout
flagged = jax.jit(lambda s: any_flags(ensemble_rollout(sc.config, sc.params, s, sc.walls,
                                                       n_blocks=4, observe=obs)[1]))
assert int(flagged(states)) == 0
assert int(jax.jit(any_flags)(np.asarray([0, 4, 1, 64], np.int32))) == 69
print("ok")
"""


@pytest.mark.slow
def test_sharded_ensemble_equals_the_unsharded_one():
    run_on_two_host_devices(SCRIPT)
