"""Time integration: Monaghan's predictor-corrector step and the rematerialised rollout.

The rollout is ``lax.scan`` over *blocks*. A block rebuilds the neighbour table once
and then takes ``config.rebuild_every`` steps with it; after each step it tracks the
largest displacement since the build and flags SKIN_EXCEEDED when it passes half the
skin. Every step is checkpointed, so the backward pass keeps each block's table and
each step's state and recomputes one step at a time; when that would pass REMAT_BUDGET,
blocks are grouped into checkpointed chunks as well, and memory grows like
(blocks / chunk + chunk) blocks plus one step's residuals.

``advance`` is the forward-only run the driver uses: the table is carried from step to
step and rebuilt only when a particle could pass half the skin before the next one
(2D nx = 40 `sph` to t = 0.3 s: one build every 7.8 steps instead of every 5, then 2
after the impact broke the skin and re-ran a chunk; 0.93 against 0.71 M
particle-steps/s). Gradients and vmapped ensembles keep the fixed blocks of
``rollout``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec as P

from jaxsph import boundary
from jaxsph.neighbors import (
    NEIGHBOR_OVERFLOW,
    SKIN_EXCEEDED,
    SOLID_NEIGHBOR_OVERFLOW,
    Table,
    build_table,
    build_wall_table,
)
from jaxsph.physics import Maxima, pair_speed, rates
from jaxsph.state import Config, Params, State

Observe = Callable[[Config, State], object]


AXIS = "p"  # mesh axis of the particle shards


def _axpy(a, x: State, y) -> State:
    return State(*(xi + a * yi for xi, yi in zip(x, y, strict=True)))


def _sharded(config: Config) -> bool:
    return config.shards > 1


def _full(config: Config, local: State) -> State:
    """All fluid particles from this shard's rows (identity without sharding)."""
    if not _sharded(config):
        return local
    return State(*(jax.lax.all_gather(x, AXIS, tiled=True) for x in local))


#: The step limits of section 3, in the order that stable_dt and step_ratios use.
LIMITS = ("acoustic", "force", "viscous")


def _inverse_limits(config: Config, nu, alpha, mu, acc, nu_t):
    """1 / each step limit of section 3, in 1/s, in LIMITS order: acoustic
    (c0 + mu) / (0.3 h), force sqrt(|dv/dt| / h) / 0.3, viscous (nu + nu_t) / (0.125 h^2),
    the artificial viscosity counting as alpha c0 h / (2 (d + 2)). Plain arithmetic, so
    it serves Python floats (stable_dt) and traced maxima (step_ratios) alike."""
    h, ph = config.h, config.physics
    visc = (nu + nu_t) if ph.viscosity != "none" else 0.0 * nu_t
    if ph.artificial:
        visc = visc + alpha * config.c0 * h / (2 * (config.dim + 2))
    return (config.c0 + mu) / (0.3 * h), (acc / h) ** 0.5 / 0.3, visc / (0.125 * h**2)


def stable_dt(config: Config, params: Params, *, v_max: float = 0.0, nu_t_max: float = 0.0):
    """The step limits of section 3, in s (Python floats): (acoustic, body force,
    viscous), with the pair term mu = v_max, |dv/dt| = g and nu_t = nu_t_max. With the
    defaults this is the limit at the start of a run from rest; a limit that nothing
    sets is math.inf."""
    acc = config.g if config.physics.gravity else 0.0
    inv = _inverse_limits(config, float(params.nu), float(params.alpha), v_max, acc, nu_t_max)
    return tuple(1.0 / float(x) if x > 0 else math.inf for x in inv)


def step_ratios(config: Config, params: Params, mu, maxima: Maxima):
    """dt over each limit of section 3, (3,) in LIMITS order, from the acoustic pair
    term ``mu`` (physics.pair_speed) and a rate evaluation's Maxima, each reduced over
    all shards. A ratio above 1 breaks that limit."""
    mu, acc, nu_t = (_global_max(config, x) for x in (mu, *maxima))
    inv = _inverse_limits(config, params.nu, params.alpha, mu, acc, nu_t)
    return config.dt * jnp.stack([jnp.asarray(x, mu.dtype) for x in inv])


def pc_step(config: Config, params: Params, state: State, walls, table: Table, *,
            maxima: bool = False):  # fmt: skip
    """One time step from two rate evaluations R (section 3; Monaghan 1989).

    Both integrators predict phi^{n+1/2} = phi^n + dt/2 R(phi^n) and evaluate R there.
    Physics.integrator 'pc' (the paper's) corrects phi^{n+1/2} = phi^n + dt/2
    R(phi^{n+1/2}) and ends at phi^{n+1} = 2 phi^{n+1/2} - phi^n = phi^n + dt
    R(phi^{n+1/2}): the explicit midpoint rule, which scales a linear mode of
    eigenvalue lambda by 1 + z + z^2 / 2 (z = lambda dt; modes.step_factor) and so
    amplifies an undamped oscillation. 'verlet' takes the same velocity, v^{n+1} = v^n
    + dt a(phi^{n+1/2}), and moves the positions and densities with the mean velocity
    of the step, (v^n + v^{n+1}) / 2, through the midpoint's geometry: x' and rho'
    are linear in the velocity at fixed positions and densities (XSPH, continuity), so
    that is R(phi^{n+1/2}) plus the linear part applied to (v^n + v^{n+1}) / 2 -
    v^{n+1/2} = dt/2 (a^{n+1/2} - a^n), a third evaluation of only those sums. On a
    linear oscillation this is position Verlet, which keeps its amplitude for omega
    dt < 2; it is second order like 'pc'.

    Positions move with the XSPH velocity where XSPH is on. Inside a sharded rollout
    ``state`` and ``table`` are this shard's rows; partners come from the all-gathered
    state. With ``maxima`` it returns (new state, the physics.Maxima of phi^n from the
    predictor's rate evaluation).
    """
    half = 0.5 * config.dt
    axis = AXIS if _sharded(config) else None

    def rate(s, maxima=False, cfg=config):
        # The arithmetic runs in the velocity's precision. Precision 'mixed' holds the
        # positions and densities in float64 over float32 arithmetic
        # (scenes.base.with_arithmetic): they enter physics.partners as they are, which
        # rounds them after the pair differences and the equation of state.
        return rates(cfg, params, _full(cfg, s), walls, table, rows=s, axis_name=axis,
                     maxima=maxima)  # fmt: skip

    r0, mx = rate(state, True) if maxima else (rate(state), None)
    mid = _axpy(half, state, r0)
    r1 = rate(mid)
    if config.physics.integrator == "pc":
        corrected = _axpy(half, state, r1)
        new = State(*(2.0 * c - s for c, s in zip(corrected, state, strict=True)))
    else:
        # The velocity-linear part of x' and rho' at the midpoint, applied to the
        # velocity change dv: the rates at velocity dv without density diffusion, which
        # does not scale with it, and without the terms that act only on dv/dt, which
        # this pass does not use (the viscous sums, nu_t's square root among them).
        linear = config.replace(physics=dataclasses.replace(
            config.physics, density_diffusion="none", viscosity="none", artificial=False,
            les=False, wall_friction=False, wall_shear=False))  # fmt: skip
        dv = half * (r1.velocity - r0.velocity)
        r_dv = rate(State(mid.position, dv.astype(mid.velocity.dtype), mid.density), cfg=linear)
        r1 = r1._replace(position=r1.position + r_dv.position, density=r1.density + r_dv.density)
        new = _axpy(config.dt, state, r1)
    new = boundary.reflect_into_fluid_side(config, new)
    return (new, mx) if maxima else new


def neighbor_table(config: Config, state: State, walls, *, query_start=0, n_query=None) -> Table:
    """Neighbour table of fluid particles query_start ... (all by default) among all
    points, with cutoff 2h + skin. ``state`` holds every fluid particle."""
    n_query = config.n_fluid if n_query is None else n_query
    points, active, ghosts, flags = boundary.table_points(config, state, walls)
    table = build_table(
        points,
        n_query,
        grid=config.grid,
        r_cut=config.r_list,
        cell_cap=config.cell_cap,
        k_cap=config.k_cap,
        query_start=query_start,
        active=active,
    )
    table = table._replace(ghosts=ghosts, flags=table.flags | flags)
    if config.n_solid:
        table = _solid_table(config, points, table)
    if not config.n_wall:
        return table
    rows, index, mask, flags = build_wall_table(
        jax.lax.dynamic_slice_in_dim(state.position, query_start, n_query),
        walls[: config.n_wall],
        grid=config.grid,
        r_cut=config.r_list,
        cell_cap=config.wall_cell_cap,
        rows_cap=config.wall_rows,
        k_cap=config.kw_cap,
    )
    return table._replace(
        wall_rows=rows, wall_index=index, wall_mask=mask, flags=table.flags | flags
    )


def _solid_table(config: Config, points, table: Table) -> Table:
    """``table`` with the fluid partners of every obstacle particle (Table.solid_index),
    a SOLID_NEIGHBOR bit where one has more than config.ks_cap."""
    fluid = jnp.arange(points.shape[0]) < config.n_fluid
    solid = build_table(points, config.n_solid, grid=config.grid, r_cut=config.r_list,
                        cell_cap=config.cell_cap, k_cap=config.ks_cap,
                        query_start=config.solid_start, active=fluid)  # fmt: skip
    over = jnp.where(solid.flags & NEIGHBOR_OVERFLOW, SOLID_NEIGHBOR_OVERFLOW, 0)
    flags = table.flags | (solid.flags & ~NEIGHBOR_OVERFLOW) | over
    return table._replace(solid_index=solid.index, solid_mask=solid.mask,
                          flags=flags.astype(jnp.int32))  # fmt: skip


def _table(config: Config, state: State, walls) -> Table:
    """The neighbour table of ``state``'s rows (this shard's, inside a sharded run)."""
    full = _full(config, jax.lax.stop_gradient(state))
    n_rows = state.position.shape[0]
    start = jax.lax.axis_index(AXIS) * n_rows if _sharded(config) else 0
    return neighbor_table(config, full, walls, query_start=start, n_query=n_rows)


def _global_max(config: Config, x):
    return jax.lax.pmax(x, AXIS) if _sharded(config) else x


def _max_norm2(a):
    return jnp.max(jnp.sum(a * a, axis=-1))


def block(config: Config, params: Params, state: State, walls, *, remat: bool = True):
    """Rebuild the table, then take ``rebuild_every`` steps. Returns (state, flags)."""
    table = _table(config, state, walls)
    x0 = jax.lax.stop_gradient(state.position)

    def body(carry, _):
        s, dmax = carry
        s = pc_step(config, params, s, walls, table)
        disp = _max_norm2(jax.lax.stop_gradient(s.position) - x0)
        return (s, jnp.maximum(dmax, disp)), None

    body = jax.checkpoint(body) if remat else body
    zero = jnp.zeros_like(x0[0, 0])  # derived from the rows, so it is per-shard too
    (state, dmax2), _ = jax.lax.scan(body, (state, zero), None, length=config.rebuild_every)
    skin = jnp.where(dmax2 > (0.5 * config.skin) ** 2, SKIN_EXCEEDED, 0)
    flags = _global_max(config, (table.flags | skin).astype(jnp.int32))
    return state, flags


#: advance() rebuilds the table before a step when the largest displacement since the
#: last build plus REBUILD_MARGIN times the largest displacement one step can make
#: (dt |v|max, or the last step's, whichever is larger) would pass half the skin. A
#: step's displacement is dt times the XSPH velocity at the midpoint, which differs
#: from dt |v| by the XSPH correction (at most eps |v_ab|) and dt / 2 times the
#: acceleration: a margin of 2 covers both on the cases here, and a step that still
#: outruns it is caught exactly (SKIN_EXCEEDED).
REBUILD_MARGIN = 2.0


def advance(
    config: Config,
    params: Params,
    state: State,
    walls,
    *,
    n_obs: int,
    obs_every: int,
    observe: Observe | None = None,
    margin: float = REBUILD_MARGIN,
):
    """Advance ``n_obs * obs_every`` steps, rebuilding the table only when needed.

    The forward-only counterpart of ``rollout``, for the driver: the table is carried
    from step to step and rebuilt (``lax.cond``) when a particle could otherwise move
    more than half the skin since the last build (see REBUILD_MARGIN), or before every
    step with ``margin = math.inf``. After each step the exact test runs as in ``rollout``:
    SKIN_EXCEEDED is set when some particle did pass half the skin.

    Returns (final state, observations after every obs_every steps (n_obs, ...),
    flags, number of table builds, step_ratios for each observation interval
    (n_obs, 3): dt over the acoustic (its pair term at the observed state), force and
    viscous limits (the largest over the interval's steps)). Not for ``jax.grad`` (the
    carried table would be stored at every step) nor for ``jax.vmap`` (a batched
    condition runs both branches): use ``rollout`` there. config, n_obs, obs_every,
    observe and margin are static.
    """
    limit = 0.5 * config.skin
    every_step = margin == math.inf

    def build(s):
        return _table(config, s, walls), s.position

    def step(carry, _):
        # d2: the largest squared displacement since the build (over all shards);
        # last2: this shard's largest squared displacement in the last step.
        s, table, x0, d2, last2, n_builds, flags, worst = carry
        if every_step:  # the carried table is the one built for s
            need = jnp.asarray(True)
        else:
            move2 = jnp.maximum(last2, config.dt**2 * _max_norm2(s.velocity))
            u = jnp.sqrt(_global_max(config, move2))
            need = jnp.sqrt(d2) + margin * u > limit
            table, x0 = jax.lax.cond(need, build, lambda _: (table, x0), s)
        new, mx = pc_step(config, params, s, walls, table, maxima=True)
        last2 = _max_norm2(new.position - s.position)
        d2 = _global_max(config, _max_norm2(new.position - x0))
        flags = flags | table.flags | jnp.where(d2 > limit**2, SKIN_EXCEEDED, 0)
        if every_step:
            table, x0 = build(new)
        n_builds = n_builds + need.astype(jnp.int32)
        worst = Maxima(*(jnp.maximum(a, b) for a, b in zip(worst, mx, strict=True)))
        return (new, table, x0, d2, last2, n_builds, flags, worst), None

    def one(carry, _):
        carry, _ = jax.lax.scan(step, carry, None, length=obs_every)
        obs = observe(config, _full(config, carry[0])) if observe is not None else None
        # The pair term of the acoustic limit at the observed state (pair_speed: once
        # an interval, not every step), the other maxima over the interval's steps.
        s, table, worst = carry[0], carry[1], carry[-1]
        mu = pair_speed(config, _full(config, s), walls, table, rows=s)
        zeros = Maxima(*(jnp.zeros_like(x) for x in worst))
        return (*carry[:-1], zeros), (obs, step_ratios(config, params, mu, worst))

    def scan(params, state, walls):
        zero = jnp.zeros_like(state.position[0, 0])
        table = _table(config, state, walls)
        # In every-step mode each step builds the table of its new state, so a call
        # counts n_steps + 1 builds: this initial one, and one after each step (the
        # last serves only the interval's pair term).
        carry = (state, table, state.position, zero, zero, jnp.int32(1), table.flags)
        (state, *_, n_builds, flags, _), (obs, ratios) = jax.lax.scan(
            one, (*carry, Maxima(zero, zero)), None, length=n_obs
        )
        # Every step's table and skin bits are in flags, and the skin test is global;
        # the table's overflow bits are per shard. The ratios are global maxima.
        return state, obs, _global_max(config, flags.astype(jnp.int32)), n_builds, ratios

    return _on_mesh(config, scan, (P(), P(), P()))(params, state, walls)


def _chunk_size(n: int) -> int:
    """A divisor of n near sqrt(n), for the two-level checkpointed scan."""
    best = 1
    for c in range(1, int(math.isqrt(n)) + 1):
        if n % c == 0:
            best = c
    return best


#: Reverse-mode memory, in bytes, that ``rollout`` may spend on keeping every block's
#: table and every step's state for the backward pass. Within it, the backward pass
#: recomputes each step once from its stored state: one forward run, then one forward
#: and one backward per step (2D nx = 20 `les` gradient: 14.3 s against 17.7 s with
#: chunks). Past it, blocks are grouped into checkpointed chunks of about sqrt(n_blocks),
#: which costs one forward run more but keeps memory near sqrt(n_blocks) blocks. A
#: vmapped rollout spends it per member.
REMAT_BUDGET = 512 * 2**20


def _nbytes(tree) -> int:
    return sum(math.prod(x.shape) * x.dtype.itemsize for x in jax.tree.leaves(tree))


def reverse_bytes(config: Config, state: State, walls) -> int:
    """Bytes that the backward pass keeps for one block when every step is checkpointed:
    its table and its steps' states, over all shards; state holds every fluid particle.
    Traces one table build, runs none (within 1.2 % of the residuals of the block's VJP
    in 2D nx = 10 and 40 and the 3D slab, at a third of the tracing time)."""
    table = jax.eval_shape(lambda s: _table(config.replace(shards=1), s, walls), state)
    return _nbytes(table) + config.rebuild_every * _nbytes(state)


def rollout(
    config: Config,
    params: Params,
    state: State,
    walls,
    *,
    n_blocks: int,
    observe: Observe | None = None,
    remat: bool = True,
    budget: int = REMAT_BUDGET,
):
    """Advance ``n_blocks * rebuild_every`` steps.

    Returns (final state, observations stacked over blocks (n_blocks, ...), flags), where
    observations are ``observe(config, state)`` after each block (None if not given) and
    flags is the OR of every block's overflow bits (an int32 neighbors.Overflow word).
    Pure and jit/grad/vmap compatible; config, n_blocks, observe, remat and budget are
    static.

    remat: checkpoint every step, and group blocks into checkpointed chunks when the
    backward pass would otherwise keep more than ``budget`` bytes (see REMAT_BUDGET).
    Checkpointing a whole block instead, and keeping every residual of its steps, was
    slower (2D nx = 10 `sph`: 3.94 against 3.74 s with chunks).

    With config.shards > 1 the whole scan runs under shard_map: each device owns a
    block of fluid rows, and the state is all-gathered before every rate evaluation
    (two per step) and every observation.
    """
    inner = _chunk_size(n_blocks)
    chunks = (
        remat
        and inner > 1
        and n_blocks * reverse_bytes(config, state, walls) / config.shards > budget
    )

    def one(carry, _):
        s, flags = carry
        s, f = block(config, params, s, walls, remat=remat)
        obs = observe(config, _full(config, s)) if observe is not None else None
        return (s, flags | f), obs

    def scan(params, state, walls):
        carry0 = (state, jnp.zeros((), jnp.int32))
        if not chunks:
            (state, flags), obs = jax.lax.scan(one, carry0, None, length=n_blocks)
            return state, obs, flags

        def chunk(carry, _):
            return jax.lax.scan(one, carry, None, length=inner)

        (state, flags), obs = jax.lax.scan(
            jax.checkpoint(chunk), carry0, None, length=n_blocks // inner
        )
        obs = jax.tree.map(lambda a: a.reshape((n_blocks,) + a.shape[2:]), obs)
        return state, obs, flags

    return _on_mesh(config, scan, (P(),))(params, state, walls)


def _on_mesh(config: Config, scan, extra_out):
    """``scan(params, state, walls) -> (state, *replicated)`` as is, or with
    config.shards > 1 under shard_map: each device owns a block of fluid rows."""
    if not _sharded(config):
        return scan
    mesh = jax.sharding.Mesh(np.asarray(jax.devices()[: config.shards]), (AXIS,))
    rows = P(AXIS)
    return jax.shard_map(
        scan,
        mesh=mesh,
        in_specs=(P(), State(rows, rows, rows), P()),
        out_specs=(State(rows, rows, rows), P()) + tuple(extra_out),
        # Observations, flags and counts are computed from all-gathered or
        # pmax-reduced values, so they are replicated; the checker cannot see
        # through all_gather.
        check_vma=False,
    )
