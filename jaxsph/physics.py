"""Rates of change of the fluid state for a given neighbour table.

One call computes every pair quantity (r_ab, |r_ab|, W, grad W) once and shares it
between the velocity-gradient pass (for the Smagorinsky nu_t), the continuity,
momentum and XSPH sums. Only the terms that ``config.physics`` switches on are traced.

Pair fields are kept as structure of arrays: a vector over the (N, K) table is a tuple
of d arrays of shape (N, K), never an (N, K, d) array. XLA's CPU backend vectorises
along the last axis, and a last axis of length 2 or 3 left most of each vector
register empty: the same pressure-and-continuity sums ran 2x faster in this layout
(2D nx = 40, 3200 x 46 slots: 1.65 against 3.32 ms per evaluation).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxsph import boundary
from jaxsph.kernel import cubic_spline, cubic_spline_dr
from jaxsph.neighbors import Table
from jaxsph.state import Config, Params, State

#: A vector field over the table: d arrays (N, K), one per component.
Vec = tuple[jax.Array, ...]


class Rates(NamedTuple):
    """d/dt of the state: dx/dt = v_hat (N, d), dv/dt (N, d), drho/dt (N,)."""

    position: jax.Array
    velocity: jax.Array
    density: jax.Array


class Maxima(NamedTuple):
    """What a rate evaluation knows of section 3's step limits, over its table's rows
    (scalars): acc = max_a |dv_a/dt| (m/s^2, gravity and wall forces included) and
    nu_t = max_a nu_t,a (m^2/s; zero without the eddy viscosity). The limits'
    velocity term comes from ``pair_speed``; integrate.step_ratios combines them."""

    acc: jax.Array
    nu_t: jax.Array


def pressure(config: Config, density):
    """Tait equation of state (eq. 22): p = B ((rho / rho0)^gamma - 1), in Pa.

    An integer gamma (7) is raised by multiplications, not exp(gamma log x): XLA fuses
    the equation of state into the partners' gather, so it runs once per table slot."""
    gamma = int(config.gamma) if float(config.gamma).is_integer() else config.gamma
    return config.B * ((density / config.rho0) ** gamma - 1.0)


def _dot(a: Vec, b: Vec):
    return sum(ai * bi for ai, bi in zip(a, b, strict=True))


def _minus(a, b: Vec) -> Vec:
    """a_i[:, None] - b_i per component: a (N, d) row values, b the partners'."""
    return tuple(a[:, i : i + 1] - bi for i, bi in enumerate(b))


class Pairs(NamedTuple):
    """Per-pair geometry over the (N, K) table; entries outside ``valid`` are zero."""

    r_ab: Vec
    r2: jax.Array  # |r_ab|^2, safe (1 where masked)
    q: jax.Array
    w: jax.Array
    grad_w: Vec
    valid: jax.Array  # a real partner at r > 0


def pair_geometry(config: Config, x_a, x_b: Vec, mask, *, dtype=None) -> Pairs:
    """Kernel values and gradients for every table entry (double-where safe at r = 0).

    x_a: (N, d) the rows' positions; x_b: the partners' positions, per component.
    dtype: the arithmetic's precision, to which r_ab is rounded after the difference
    (None: the positions').
    """
    r_ab = _minus(x_a, x_b)
    if dtype is not None:
        r_ab = tuple(r.astype(dtype) for r in r_ab)
    r2_raw = _dot(r_ab, r_ab)
    valid = mask & (r2_raw > 0.0)
    r2 = jnp.where(valid, r2_raw, 1.0)
    r = jnp.sqrt(r2)
    q = r / config.h
    w = jnp.where(valid, cubic_spline(q, config.h, config.dim), 0.0)
    dwdr_r = jnp.where(valid, cubic_spline_dr(q, config.h, config.dim), 0.0) / r
    return Pairs(r_ab, r2, q, w, tuple(dwdr_r * ri for ri in r_ab), valid)


def velocity_gradient(config: Config, v_ab: Vec, rho_b, pairs: Pairs):
    """(grad v)_a = sum_b (m_b / rho_b) (v_b - v_a) (x) grad_a W_ab (eq. 27), (N, d, d) in 1/s.

    Element [a, i, j] is d v_i / d x_j; v_ab = v_a - v_b. Walls are left out (they are
    not in the table).
    """
    vol = jnp.where(pairs.valid, -config.mass / rho_b, 0.0)
    rows = [[jnp.sum(vol * vi * gj, axis=1) for gj in pairs.grad_w] for vi in v_ab]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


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
        rdw = _dot(pairs.r_ab, pairs.grad_w)
        coef = 4.0 * nu_ab * rdw / ((rho_a[:, None] + rho_b) * (pairs.r2 + eta2))
        c_vel = jnp.where(pairs.valid, m * coef, 0.0)
    if ph.artificial:
        coef = params.alpha * config.c0 * config.h * vr / (rho_bar * (pairs.r2 + eta2))
        art = jnp.where(pairs_on, m * coef, 0.0)
        c_grad = art if c_grad is None else c_grad + art
    return c_grad, c_vel


def _pair_sum(pairs: Pairs, v_ab: Vec, c_grad, c_vel, c_r=None):
    """sum_b (c_grad grad W + c_vel v_ab + c_r r_ab), (N, d); each coefficient (N, K)
    or None where its term is off."""
    terms = [(c, v) for c, v in ((c_grad, pairs.grad_w), (c_vel, v_ab), (c_r, pairs.r_ab))
             if c is not None]  # fmt: skip
    comps = [sum(c * v[i] for c, v in terms) for i in range(len(v_ab))]
    return jnp.stack([jnp.sum(x, axis=1) for x in comps], axis=-1)


def _gather(columns, index) -> list[jax.Array]:
    """Each (P,) column gathered at the (N, K) table. One gather per column: faster
    than one gather of the (C, P) stack (2D nx = 40 `les`: 2.88 against 3.45 ms per
    evaluation) or of the (P, C) rows (4.69 ms, with the (N, K, d) layout)."""
    return [c[index] for c in columns]


def wall_acceleration(config: Config, params: Params, x_a, v_a, rho_a, nu_t_a, walls, table):
    """Accelerations (R, d) of the wall table's rows (table.wall_rows) from the wall
    particles: the Monaghan-Kajtar repulsion and, with ``physics.wall_friction``, the
    viscous terms with a wall at rest (density rho0, and the fluid's own eddy
    viscosity). x_a, v_a, rho_a, nu_t_a: the rows' values (nu_t_a None without LES)."""
    ph = config.physics
    d = config.dim
    x_w = tuple(_gather([walls[:, i] for i in range(d)], table.wall_index))
    pairs = pair_geometry(config, x_a, x_w, table.wall_mask)
    c_wall = boundary.wall_coefficient(config, params.wall_k, pairs.r2, pairs.q, pairs.valid)
    v_ab = tuple(jnp.broadcast_to(v_a[:, i : i + 1], pairs.r2.shape) for i in range(d))
    c_grad = c_vel = None
    if ph.wall_friction:
        vr = _dot(v_ab, pairs.r_ab)
        nu_ab = params.nu if nu_t_a is None else params.nu + nu_t_a[:, None]
        rho_w = jnp.full_like(pairs.r2, config.rho0)
        c_grad, c_vel = _viscous(config, params, pairs, vr, rho_a, rho_w, nu_ab)
    return _pair_sum(pairs, v_ab, c_grad, c_vel, c_wall)


def density_diffusion(config: Config, params: Params, rho_a, rho_b, pairs: Pairs):
    """The delta-SPH density-diffusion term added to eq. 18's drho_a/dt, (N,) in kg/m^3/s:

        D_a = delta h c0 sum_b 2 psi_ab (r_ab . grad_a W_ab) / (r_ab^2 + eta^2) m / rho_b,

    delta h c0 times the SPH Laplacian of the density (Molteni & Colagrossi 2009) with
    psi_ab = rho_a - rho_b ('molteni'), or, for 'fourtakis' with gravity on, minus the
    hydrostatic density difference of the pair to first order, (rho0 g / c0^2) (y_b -
    y_a), so that a hydrostatic column is not diffused (Fourtakis et al. 2019, the
    form DualSPHysics uses by default). rho_a (N,), rho_b (N, K); the pairs include the
    mirror ghosts, whose densities carry the hydrostatic increment across the bed
    (boundary.extend), so the bed sees a continuous hydrostatic profile. Wall
    particles are not in the table and take no part."""
    psi = rho_a[:, None] - rho_b
    if config.physics.density_diffusion == "fourtakis" and config.physics.gravity:
        psi = psi + (config.rho0 * config.g / config.c0**2) * pairs.r_ab[1]
    eta2 = 0.01 * config.h**2
    rdw = _dot(pairs.r_ab, pairs.grad_w)
    coef = jnp.where(pairs.valid, psi * rdw / ((pairs.r2 + eta2) * rho_b), 0.0)
    return (2.0 * params.delta * config.h * config.c0 * config.mass) * jnp.sum(coef, axis=1)


class Partners(NamedTuple):
    """The table rows' own values and what their partners contribute, over (N, K)."""

    x_a: jax.Array  # (N, d) positions
    v_a: jax.Array  # (N, d) velocities
    rho_a: jax.Array  # (N,) densities
    v_b: Vec  # the partners' velocities (the mirrored ones for ghosts)
    v_ab: Vec  # v_a - v_b
    rho_b: jax.Array
    pr_b: jax.Array  # p_b / rho_b^2
    vr: jax.Array  # v_ab . r_ab
    pairs: Pairs
    pr_a: jax.Array  # p_a / rho_a^2


def partners(config: Config, state: State, walls, table: Table, *, rows: State | None = None):
    """Gather the partners of ``table``'s rows (``rows``, all of ``state`` by default):
    fluid particles and ghosts (boundary.py), with their pair geometry. The EOS power
    is taken per particle, not per pair; a field that a caller leaves unused is not
    computed under jit.

    The arithmetic runs in the velocity's precision. Positions and densities held in
    float64 under float32 arithmetic (precision 'mixed') are rounded only after the
    differences r_ab = x_a - x_b (whose float32 rounding at x = 0.3 m is 3e-8 m, 4e-6
    dx at nx = 20) and the equation of state. On the nx = 20 still tank (c0 = 16.9 m/s)
    the Tait power of the float32-rounded densities is off by up to 3.2e-2 Pa (7 ulp of
    rho), 3e-4 of the hydrostatic pressure step across h; p / rho^2 taken in float64
    and then rounded is off by 5.7e-5 Pa (tests/test_precision.py)."""
    d = config.dim
    solid = (table.solid_index, table.solid_mask) if config.n_solid else None
    pos, vel, rho = boundary.extend(config, state, walls, table.ghosts, solid=solid)
    dtype = vel.dtype
    columns = [pos[:, i] for i in range(d)] + [vel[:, i] for i in range(d)]
    pr = pressure(config, rho) / rho**2
    gathered = _gather(columns + [rho.astype(dtype), pr.astype(dtype)], table.index)
    x_b, v_b = tuple(gathered[:d]), tuple(gathered[d : 2 * d])
    x_a, v_a, rho_a = rows if rows is not None else state
    pr_a = (pressure(config, rho_a) / rho_a**2).astype(dtype)
    pairs = pair_geometry(config, x_a, x_b, table.mask, dtype=dtype)
    v_ab = _minus(v_a, v_b)
    return Partners(x_a.astype(dtype), v_a, rho_a.astype(dtype), v_b, v_ab, gathered[2 * d],
                    gathered[2 * d + 1], _dot(v_ab, pairs.r_ab), pairs, pr_a)  # fmt: skip


def _eddy_viscosity(config: Config, params: Params, table: Table, p: Partners):
    """nu_t (N,) of the table's rows from eq. 27's velocity gradient: over the fluid and
    ghost partners, whose velocities are the no-slip ones at the tank faces where
    Physics.wall_shear asks for it (boundary.no_slip_flips)."""
    v_grad = p.v_ab
    if config.physics.wall_shear and config.no_slip:
        u_b = []
        for v, ranges in zip(p.v_b, boundary.no_slip_flips(config), strict=True):
            flip = None
            for a, b in ranges:
                inside = (table.index >= a) & (table.index < b)
                flip = inside if flip is None else flip | inside
            u_b.append(v if flip is None else jnp.where(flip, -v, v))
        v_grad = _minus(p.v_a, tuple(u_b))
    return eddy_viscosity(config, params, velocity_gradient(config, v_grad, p.rho_b, p.pairs))


def rates(
    config: Config,
    params: Params,
    state: State,
    walls,
    table: Table,
    *,
    rows: State | None = None,
    axis_name: str | None = None,
    maxima: bool = False,
) -> Rates | tuple[Rates, Maxima]:
    """Right-hand sides of eqs. (12), (18) and (20) for the fluid particles of ``table``.

    walls: (Nw, d) wall positions. table: neighbours of the fluid particles among all
    points (see boundary.py for the layout), and their wall partners. By default the
    table covers every fluid particle; inside a shard_map it covers one shard's
    ``rows`` (their State), and ``axis_name`` names the mesh axis over which the eddy
    viscosity is all-gathered. With ``maxima`` it returns (Rates, Maxima): what the
    step limits need, for this table's rows.
    """
    ph = config.physics
    m = config.mass
    p = partners(config, state, walls, table, rows=rows)
    x_a, v_a, rho_a, _, v_ab, rho_b, pr_b, vr, pairs, pr_a = p

    # Every pair term is a coefficient times grad W, v_ab or r_ab, summed over partners.
    # The pressure gradient (eq. 20).
    c_grad = jnp.where(pairs.valid, -m * (pr_a[:, None] + pr_b), 0.0)
    c_vel = None
    nu_t = None
    if ph.viscosity != "none" or ph.artificial:
        nu_ab = params.nu
        if ph.les and ph.viscosity != "none":
            nu_t = _eddy_viscosity(config, params, table, p)
            nu_t_all = (
                nu_t if axis_name is None else jax.lax.all_gather(nu_t, axis_name, tiled=True)
            )
            nu_t_b = boundary.extend_scalar(config, nu_t_all, table.ghosts)[table.index]
            nu_ab = nu_ab + 0.5 * (nu_t[:, None] + nu_t_b)
        c_visc, c_vel = _viscous(config, params, pairs, vr, rho_a, rho_b, nu_ab)
        if c_visc is not None:
            c_grad = c_grad + c_visc
    c_r = None
    if ph.obstacle_backstop and config.n_solid:
        on_solid = pairs.valid & (table.index >= config.solid_start)
        c_r = boundary.wall_coefficient(config, params.wall_k, pairs.r2, pairs.q, on_solid,
                                        beta=1.0)  # fmt: skip
    acc = _pair_sum(pairs, v_ab, c_grad, c_vel, c_r)
    if config.n_wall:
        r = table.wall_rows
        acc_w = wall_acceleration(config, params, x_a[r], v_a[r], rho_a[r],
                                  None if nu_t is None else nu_t[r], walls, table)  # fmt: skip
        acc = acc.at[r].add(acc_w)
    dx = v_a
    if ph.xsph:
        rho_bar = 0.5 * (rho_a[:, None] + rho_b)
        # The obstacles' particles stay out of the XSPH mean: it smooths the fluid's
        # velocity, and a wall at rest would drag the flow along it.
        moving = pairs.valid & (table.index < config.solid_start) if config.n_solid else pairs.valid
        c_x = jnp.where(moving, params.eps * m * pairs.w / rho_bar, 0.0)
        dx = v_a - jnp.stack([jnp.sum(c_x * vi, axis=1) for vi in v_ab], axis=-1)
    # Continuity (eq. 18 without the density-correlation term), with the raw velocities
    # (the paper's) or with the XSPH ones that move the particles (Physics.continuity).
    v_moved = v_ab if ph.continuity == "particle" else _xsph_pairs(config, state, walls,
                                                                  table, dx, axis_name)  # fmt: skip
    drho = m * jnp.sum(_dot(v_moved, pairs.grad_w), axis=1)
    if ph.density_diffusion != "none":
        drho = drho + density_diffusion(config, params, rho_a, rho_b, pairs)
    if ph.gravity:
        acc = acc.at[:, 1].add(-config.g)
    out = Rates(position=dx, velocity=acc, density=drho)
    if not maxima:
        return out
    acc_max = jnp.sqrt(jnp.max(jnp.sum(acc * acc, axis=-1)))
    nu_t_max = jnp.zeros_like(acc_max) if nu_t is None else jnp.max(nu_t).astype(acc.dtype)
    return out, Maxima(acc=acc_max, nu_t=nu_t_max)


def _xsph_pairs(config: Config, state: State, walls, table: Table, v_hat, axis_name) -> Vec:
    """v_hat_a - v_hat_b over the table, for Physics.continuity = 'xsph': v_hat (N, d)
    the XSPH velocity of the table's rows, all-gathered over ``axis_name`` where the
    rows are a shard. The ghosts carry their parents' v_hat, mirrored; the wall and
    obstacle particles are at rest."""
    v_all = v_hat if axis_name is None else jax.lax.all_gather(v_hat, axis_name, tiled=True)
    _, vel, _ = boundary.extend(config, State(state.position, v_all, state.density), walls,
                                table.ghosts)  # fmt: skip
    return _minus(v_hat, _gather([vel[:, i] for i in range(config.dim)], table.index))


def eddy_viscosity_field(config: Config, params: Params, state: State, walls, table: Table):
    """nu_t (N,) of every fluid particle as ``rates`` computes it, for plots and tests;
    m^2/s."""
    p = partners(config, state, walls, table)
    return _eddy_viscosity(config, params, table, p)


def pair_speed(config: Config, state: State, walls, table: Table, *, rows: State | None = None):
    """max_ab |h v_ab . r_ab / (r_ab^2 + eta^2)| over the table's fluid and ghost pairs
    closer than 2h (m/s), the velocity term of the acoustic step limit.

    Apart from ``rates``: inside the rate function this one extra reduction over the
    pairs cost 20-25 % of a 2D nx = 20 `sph` step (it broke a fusion), so the forward
    run takes it once per observation interval instead of every step."""
    p = partners(config, state, walls, table, rows=rows)
    near = p.pairs.valid & (p.pairs.r2 < (2.0 * config.h) ** 2)  # in the kernel's support
    mu = jnp.where(near, jnp.abs(p.vr) / (p.pairs.r2 + 0.01 * config.h**2), 0.0)
    return config.h * jnp.max(mu)
