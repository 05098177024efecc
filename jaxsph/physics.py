"""Rates of change of the fluid state for a given neighbour table.

One call computes every pair quantity (r_ab, |r_ab|, W, grad W) once and shares it
between the velocity-gradient pass (for the Smagorinsky nu_t), the continuity,
momentum and XSPH sums. Only the terms that ``config.physics`` switches on are traced.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxsph import boundary
from jaxsph.kernel import cubic_spline, cubic_spline_dr
from jaxsph.neighbors import Table
from jaxsph.state import Config, Params, State


class Rates(NamedTuple):
    """d/dt of the state: dx/dt = v_hat (N, d), dv/dt (N, d), drho/dt (N,)."""

    position: jax.Array
    velocity: jax.Array
    density: jax.Array


def pressure(config: Config, density):
    """Tait equation of state (eq. 22): p = B ((rho / rho0)^gamma - 1), in Pa."""
    return config.B * ((density / config.rho0) ** config.gamma - 1.0)


class Pairs(NamedTuple):
    """Per-pair geometry, shapes (N, K[, d]); entries outside ``valid`` are zero."""

    r_ab: jax.Array
    r2: jax.Array  # |r_ab|^2, safe (1 where masked)
    q: jax.Array
    w: jax.Array
    grad_w: jax.Array
    valid: jax.Array  # a real partner at r > 0


def pair_geometry(config: Config, x_a, x_b, mask) -> Pairs:
    """Kernel values and gradients for every table entry (double-where safe at r = 0)."""
    r_ab = x_a[:, None, :] - x_b
    r2_raw = jnp.sum(r_ab * r_ab, axis=-1)
    valid = mask & (r2_raw > 0.0)
    r2 = jnp.where(valid, r2_raw, 1.0)
    r = jnp.sqrt(r2)
    q = r / config.h
    w = jnp.where(valid, cubic_spline(q, config.h, config.dim), 0.0)
    dwdr = jnp.where(valid, cubic_spline_dr(q, config.h, config.dim), 0.0)
    grad_w = (dwdr / r)[..., None] * r_ab
    return Pairs(r_ab, r2, q, w, grad_w, valid)


def velocity_gradient(config: Config, v_a, v_b, rho_b, pairs: Pairs):
    """(grad v)_a = sum_b (m_b / rho_b) (v_b - v_a) (x) grad_a W_ab (eq. 27), (N, d, d) in 1/s.

    Element [a, i, j] is d v_i / d x_j. Walls are left out (they are not in the table).
    """
    vol = jnp.where(pairs.valid, config.mass / rho_b, 0.0)
    dv = v_b - v_a[:, None, :]
    return jnp.einsum("nk,nki,nkj->nij", vol, dv, pairs.grad_w)


def strain_rate_norm(grad_v):
    """|S| = sqrt(2 S_ij S_ij) with S = (grad v + grad v^T) / 2, (N,) in 1/s; zero-safe."""
    s = 0.5 * (grad_v + jnp.swapaxes(grad_v, -1, -2))
    s2 = 2.0 * jnp.sum(s * s, axis=(-1, -2))
    pos = s2 > 0.0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, s2, 1.0)), 0.0)


def eddy_viscosity(config: Config, params: Params, grad_v):
    """Smagorinsky nu_t = (C_S Delta)^2 |S| with Delta = delta_h * h (eq. 26), (N,) in m^2/s."""
    return (params.cs * params.delta_h * config.h) ** 2 * strain_rate_norm(grad_v)


def _viscous(config: Config, params: Params, pairs: Pairs, vr, rho_a, rho_b, nu_ab):
    """Viscous pair coefficients (of grad W, of v_ab), (N, K) each, or None where a term
    is off: the physical/eddy viscosity nu_ab (eq. 20's PI form or Morris) and the
    artificial viscosity, on the pairs that ``physics.visc_pairs`` selects."""
    ph = config.physics
    m = config.mass
    eta2 = 0.01 * config.h**2
    rho_bar = 0.5 * (rho_a[:, None] + rho_b)
    pairs_on = pairs.valid & (vr < 0.0) if ph.visc_pairs == "approaching" else pairs.valid
    c_grad = c_vel = None
    if ph.viscosity == "pi":
        coef = params.k_visc * nu_ab * vr / (rho_bar * (pairs.r2 + eta2))
        c_grad = jnp.where(pairs_on, m * coef, 0.0)
    elif ph.viscosity == "morris":
        rdw = jnp.sum(pairs.r_ab * pairs.grad_w, axis=-1)
        coef = 4.0 * nu_ab * rdw / ((rho_a[:, None] + rho_b) * (pairs.r2 + eta2))
        c_vel = jnp.where(pairs.valid, m * coef, 0.0)
    if ph.artificial:
        coef = params.alpha * config.c0 * config.h * vr / (rho_bar * (pairs.r2 + eta2))
        art = jnp.where(pairs_on, m * coef, 0.0)
        c_grad = art if c_grad is None else c_grad + art
    return c_grad, c_vel


def _pair_sum(pairs: Pairs, v_ab, c_grad, c_vel, c_r=None, extra=()):
    """sum_b (c_grad grad W + c_vel v_ab + c_r r_ab) and the extra (N, K, m) columns,
    in one reduction (so XLA evaluates the pair geometry once): (N, d + sum m)."""
    acc = 0.0
    if c_grad is not None:
        acc = c_grad[..., None] * pairs.grad_w
    if c_vel is not None:
        acc = acc + c_vel[..., None] * v_ab
    if c_r is not None:
        acc = acc + c_r[..., None] * pairs.r_ab
    return jnp.sum(jnp.concatenate([acc, *extra], axis=-1), axis=1)


def wall_acceleration(config: Config, params: Params, x_a, v_a, rho_a, nu_t_a, walls, table):
    """Accelerations (R, d) of the wall table's rows (table.wall_rows) from the wall
    particles: the Monaghan-Kajtar repulsion and, with ``physics.wall_friction``, the
    viscous terms with a wall at rest (density rho0, and the fluid's own eddy
    viscosity). x_a, v_a, rho_a, nu_t_a: the rows' values (nu_t_a None without LES)."""
    ph = config.physics
    x_w = walls[table.wall_index]
    pairs = pair_geometry(config, x_a, x_w, table.wall_mask)
    v_ab = jnp.broadcast_to(v_a[:, None, :], pairs.r_ab.shape)
    c_wall = boundary.wall_coefficient(config, params.wall_k, pairs.r2, pairs.q, pairs.valid)
    c_grad = c_vel = None
    if ph.wall_friction:
        vr = jnp.sum(v_ab * pairs.r_ab, axis=-1)
        nu_ab = params.nu if nu_t_a is None else params.nu + nu_t_a[:, None]
        rho_w = jnp.full_like(pairs.r2, config.rho0)
        c_grad, c_vel = _viscous(config, params, pairs, vr, rho_a, rho_w, nu_ab)
    return _pair_sum(pairs, v_ab, c_grad, c_vel, c_wall)


def rates(
    config: Config,
    params: Params,
    state: State,
    walls,
    table: Table,
    rows: State | None = None,
    axis_name: str | None = None,
) -> Rates:
    """Right-hand sides of eqs. (12), (18) and (20) for the fluid particles of ``table``.

    walls: (Nw, d) wall positions. table: neighbours of the fluid particles among all
    points (see boundary.py for the layout), and their wall partners. By default the
    table covers every fluid particle; inside a shard_map it covers one shard's
    ``rows`` (their State), and ``axis_name`` names the mesh axis over which the eddy
    viscosity is all-gathered.
    """
    ph = config.physics
    m = config.mass
    d = config.dim
    pos, vel, rho = boundary.extend(config, state, walls, table.ghosts)
    # One gather of everything a partner contributes: position, velocity, density and
    # p / rho^2 (the EOS power is taken per particle, not per pair).
    packed = jnp.concatenate([pos, vel, rho[:, None], (pressure(config, rho) / rho**2)[:, None]], 1)
    gathered = packed[table.index]
    x_b, v_b = gathered[..., :d], gathered[..., d : 2 * d]
    rho_b, pr_b = gathered[..., 2 * d], gathered[..., 2 * d + 1]
    x_a, v_a, rho_a = rows if rows is not None else state
    pairs = pair_geometry(config, x_a, x_b, table.mask)
    v_ab = v_a[:, None, :] - v_b
    vr = jnp.sum(v_ab * pairs.r_ab, axis=-1)

    # Every pair term is a coefficient times grad W, v_ab or r_ab, summed over partners
    # in a single reduction. Continuity (eq. 18 without the density-correlation term),
    # with raw velocities; the pressure gradient (eq. 20).
    c_rho = jnp.where(pairs.valid, m * jnp.sum(v_ab * pairs.grad_w, -1), 0.0)
    pr_a = pressure(config, rho_a) / rho_a**2
    c_grad = jnp.where(pairs.valid, -m * (pr_a[:, None] + pr_b), 0.0)
    c_vel = None
    nu_t = None
    if ph.viscosity != "none" or ph.artificial:
        nu_ab = params.nu
        if ph.les and ph.viscosity != "none":
            nu_t = eddy_viscosity(config, params, velocity_gradient(config, v_a, v_b, rho_b, pairs))
            nu_t_all = (
                nu_t if axis_name is None else jax.lax.all_gather(nu_t, axis_name, tiled=True)
            )
            nu_t_b = boundary.extend_scalar(config, nu_t_all, table.ghosts)[table.index]
            nu_ab = nu_ab + 0.5 * (nu_t[:, None] + nu_t_b)
        c_visc, c_vel = _viscous(config, params, pairs, vr, rho_a, rho_b, nu_ab)
        if c_visc is not None:
            c_grad = c_grad + c_visc

    extra = [c_rho[..., None]]
    if ph.xsph:
        rho_bar = 0.5 * (rho_a[:, None] + rho_b)
        c_x = jnp.where(pairs.valid, params.eps * m * pairs.w / rho_bar, 0.0)
        extra.append(c_x[..., None] * (-v_ab))
    total = _pair_sum(pairs, v_ab, c_grad, c_vel, extra=extra)
    acc, drho = total[:, :d], total[:, d]
    if config.n_wall:
        r = table.wall_rows
        acc_w = wall_acceleration(config, params, x_a[r], v_a[r], rho_a[r],
                                  None if nu_t is None else nu_t[r], walls, table)  # fmt: skip
        acc = acc.at[r].add(acc_w)
    dx = v_a + total[:, d + 1 :] if ph.xsph else v_a
    if ph.gravity:
        acc = acc.at[:, 1].add(-config.g)
    return Rates(position=dx, velocity=acc, density=drho)
