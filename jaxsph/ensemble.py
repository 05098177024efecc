"""Ensembles of realisations: a scene replicated into M members that differ only by a
seeded random displacement of the initial fluid lattice, run as one vmapped rollout.

Past a predictability horizon a single run's front is one realisation of a chaotic
flow; the members' mean and spread say what the model predicts and how sharply.
``replicate`` builds the batched initial state, ``ensemble_rollout`` is the pure
vmapped rollout (for jit, jvp and grad), ``run_ensemble`` compiles and runs it with
the member axis split over the available devices, and ``mean_std`` reduces any
observable to its ensemble mean and standard deviation at each time (mean_var: the
variance, which differentiates at zero spread).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from jaxsph.integrate import Observe, rollout
from jaxsph.scenes.base import Scene
from jaxsph.state import Config, Params, State

DISTRIBUTIONS = ("uniform", "normal")
#: Mesh axis of the ensemble members.
AXIS = "m"
#: Largest displacement per coordinate, in units of dx: a member's particle stays in
#: its own lattice cell, so it cannot leave the fluid region nor reach a wall face.
MAX_DISPLACEMENT = 0.45


def replicate(
    scene: Scene, *, members: int, jitter: float, seed: int, distribution: str = "uniform"
) -> State:
    """The scene's initial State batched over ``members`` (leading axis M).

    Member m's positions are x_a + jitter dx xi_{m,a}, each coordinate of xi drawn
    independently from numpy's default_rng(seed): uniform on [-1, 1] ("uniform", the
    default: jitter is the largest displacement) or standard normal ("normal": jitter
    is the standard deviation). Displacements are clipped to MAX_DISPLACEMENT dx per
    coordinate, so every particle stays inside its lattice cell and the fluid region.
    Velocities and densities are the scene's: the hydrostatic densities of the
    lattice, which a vertical displacement dy would change by g dy / c0^2 relative
    (about 1e-5 for 0.05 dx at nx = 10), far under the 1 % compressibility that c0
    admits. The same seed gives the same displacements
    for every parameter value (common random numbers). jitter = 0 gives M copies.
    """
    if members < 1:
        raise ValueError(f"members must be at least 1, not {members}")
    if not jitter >= 0:
        raise ValueError(f"jitter must be >= 0 (in units of dx), not {jitter}")
    if distribution not in DISTRIBUTIONS:
        raise ValueError(f"distribution must be {' or '.join(DISTRIBUTIONS)}, not {distribution!r}")
    s = scene.state
    x0 = np.asarray(s.position, np.float64)
    rng = np.random.default_rng(seed)
    shape = (members,) + x0.shape
    xi = rng.uniform(-1.0, 1.0, shape) if distribution == "uniform" else rng.normal(size=shape)
    disp = np.clip(jitter * xi, -MAX_DISPLACEMENT, MAX_DISPLACEMENT) * scene.config.dx
    dtype = s.position.dtype
    return State(
        position=jnp.asarray(x0[None] + disp, dtype),
        velocity=jnp.broadcast_to(s.velocity, shape),
        density=jnp.broadcast_to(s.density, (members,) + s.density.shape),
    )


def member_mesh(members: int) -> Mesh | None:
    """A 1D Mesh over the most local devices (at least 2) that ``members`` members split
    evenly over, or None where there is one device or no such split (then they run on
    one)."""
    devices = jax.devices()
    k = max((k for k in range(2, len(devices) + 1) if members % k == 0), default=0)
    if k < 2:
        return None
    return Mesh(np.asarray(devices[:k]), (AXIS,))


def ensemble_rollout(
    config: Config,
    params: Params,
    states: State,
    walls,
    *,
    n_blocks: int,
    observe: Observe,
    batched_params: bool = False,
    remat: bool = True,
    shard: bool = True,
):
    """rollout for every member at once: jax.vmap over the leading axis of ``states``
    (and of every Params leaf with ``batched_params``).

    Returns (observations (M, n_blocks + 1, ...) including the initial state's,
    flags (M,)). Pure: use it inside jit, jvp or grad. Where the members split evenly
    over several devices (member_mesh) the batched state is constrained to
    NamedSharding(mesh, P("m")), so each device runs its own members; the results do
    not depend on the split; ``shard=False`` keeps them on one device.
    """
    mesh = member_mesh(states.position.shape[0]) if shard else None
    if mesh is not None:
        spec = NamedSharding(mesh, P(AXIS))
        states = jax.lax.with_sharding_constraint(states, State(spec, spec, spec))

    def one(p, s):
        _, obs, flags = rollout(config, p, s, walls, n_blocks=n_blocks, observe=observe,
                                remat=remat)  # fmt: skip
        first = observe(config, s)
        obs = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, obs)
        return obs, flags

    return jax.vmap(one, in_axes=(0 if batched_params else None, 0))(params, states)


_STATIC = ("config", "n_blocks", "observe", "batched_params", "remat", "shard")
_compiled = jax.jit(ensemble_rollout, static_argnames=_STATIC)


class EnsembleRun(NamedTuple):
    """t (B+1,) in s; observations (M, B+1, ...) as ``observe`` returns them; flags (M,)."""

    t: np.ndarray
    observations: object
    flags: np.ndarray


def run_ensemble(
    scene: Scene,
    states: State,
    *,
    n_blocks: int,
    observe: Observe,
    params: Params | None = None,
    batched_params: bool = False,
    shard: bool = True,
) -> EnsembleRun:
    """Run the members of ``states`` (replicate) for ``n_blocks`` neighbour-list blocks as
    one compiled, vmapped call, the member axis split over the local devices where it
    divides evenly (ensemble_rollout). params: the scene's by default; with
    ``batched_params`` every leaf has a leading axis M (one value per member).
    Returns numpy arrays; the caller checks the flags (neighbors' overflow bits)."""
    params = scene.params if params is None else params
    mesh = member_mesh(states.position.shape[0]) if shard else None
    if mesh is not None:
        spec = NamedSharding(mesh, P(AXIS))
        states = jax.device_put(states, State(spec, spec, spec))
    c = scene.config
    obs, flags = _compiled(c, params, states, scene.walls, n_blocks=n_blocks, observe=observe,
                           batched_params=batched_params, shard=shard)  # fmt: skip
    t = c.dt * c.rebuild_every * np.arange(n_blocks + 1)
    return EnsembleRun(t=t, observations=jax.tree.map(np.asarray, obs), flags=np.asarray(flags))


def any_flags(flags):
    """The bitwise OR of the members' overflow flags (M,), inside jit: one ``any`` per
    bit, because XLA's CPU backend cannot compile an OR reduction over members split
    across devices."""
    flags = jnp.asarray(flags)
    bits = [jnp.where(jnp.any((flags & (1 << b)) != 0), 1 << b, 0) for b in range(16)]
    return sum(bits).astype(jnp.int32)


def mean_var(values, axis: int = 0):
    """(mean, unbiased variance) over the member axis (ddof = 1; 0 for one member).
    Works on numpy and jax arrays; no square root, so it differentiates at zero spread."""
    xp = jnp if isinstance(values, jax.Array) else np
    m = values.shape[axis]
    mean = xp.mean(values, axis=axis)
    if m < 2:
        return mean, xp.zeros_like(mean)
    return mean, xp.sum((values - xp.expand_dims(mean, axis)) ** 2, axis=axis) / (m - 1)


def mean_std(values, axis: int = 0):
    """(mean, standard deviation) over the member axis, from mean_var."""
    xp = jnp if isinstance(values, jax.Array) else np
    mean, var = mean_var(values, axis)
    return mean, xp.sqrt(var)
