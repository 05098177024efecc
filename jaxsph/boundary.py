"""Boundary models: fixed wall particles (Monaghan & Kajtar 2009) and mirror planes.

The point array that the neighbour list sees is laid out as

    [fluid (Nf) | wall (Nw) | ghosts of image 0 (G0) | ghosts of image 1 (G1) | ...
     | obstacle particles (Ns)]

A ghost is the mirror image of a fluid particle across a plane (or across two or
three, at a corner), with the normal velocity components reversed. It takes part in
the pressure, continuity, XSPH and viscous sums as a fluid particle would, so it
supplies the fluid that is missing beyond the plane: a tank face then carries the
water's weight by its pressure, at every depth, instead of by a repulsion tuned to
one depth. Across a face normal to gravity the ghost's pressure is the parent's plus
the hydrostatic increment rho0 g (y_parent - y_ghost) (as Adami, Hu & Adams 2012 do
for their wall particles), so the pressure gradient stays continuous through the
bed; the ghost's density follows from the Tait EOS.

Only fluid particles within the list cutoff of the planes of an image have ghosts
that can matter. At every table build, ``ghost_parents`` puts those first into the
image's fixed number of slots (``config.ghost_caps``); the slots left over hold far
particles whose ghosts are kept out of the cell list, and a full image raises
neighbors.GHOST_OVERFLOW so the host can grow it.

Obstacles (axis-aligned boxes inside the tank) are filled with particles on the
fluid's lattice, after Adami, Hu & Adams (2012): they take part in every pair sum as
fluid would, at rest, with the pressure extrapolated from the fluid around each one
(their eq. 27 for a wall at rest),

    p_s = (sum_f p_f W_sf + sum_f rho_f (g . r_sf) W_sf) / sum_f W_sf,  r_sf = x_s - x_f,

and the density that the Tait EOS gives for it. So the obstacle carries the water's
pressure, hydrostatic part included, at any corner, where a mirror plane cannot. That
pressure answers the fluid's at once and is not the gradient of any energy: in still
water the sound the box reflects grows (docs/stability.md). Physics.obstacle =
'summation' gives each obstacle particle the density of the fluid around it instead,

    rho_s = max(rho0, c_s + m sum_f W_sf),

whose rate is m sum_f v_f . grad_f W_fs, the continuity equation of a particle at
rest; the pair force -m^2 (p_f / rho_f^2 + p_s / rho_s^2) grad_f W_fs is then minus
the gradient of the fluid's and the obstacles' elastic energy, which the motion
conserves. The constant c_s (Config.solid_offset, summation_offsets) is set at the
start: where fluid is within 2h of the particle, so that rho_s is the extrapolated
density then (a still start that is an equilibrium stays one); where none is, so
that the lattice full of fluid would read rho0 (S_s: the sum over the lattice sites
within 2h that fluid could fill). It is the dynamic boundary particles' density
(Crespo et al. 2007, DualSPHysics) in closed form, started from Adami's. A particle
at the waterline at the start keeps the offset of its part cover: water that later
covers it presses harder there than the extrapolation would.

They follow the Monaghan-Kajtar wall particles in the walls array (Config.n_solid) and the
ghosts in the point array; an obstacle on a mirror plane continues through it by the
kernel's reach, as the mirror image of the obstacle would.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxsph.kernel import cubic_spline, wendland_wall
from jaxsph.neighbors import GHOST_OVERFLOW, stable_order
from jaxsph.state import Config, State

FLUID, WALL, GHOST, SOLID = 0, 1, 2, 3


def point_kinds(config: Config) -> np.ndarray:
    """Kind (FLUID, WALL, GHOST) of every entry of the point array, as a numpy constant."""
    return np.concatenate(
        [
            np.full(config.n_fluid, FLUID, np.int8),
            np.full(config.n_wall, WALL, np.int8),
            np.full(config.n_ghost, GHOST, np.int8),
            np.full(config.n_solid, SOLID, np.int8),
        ]
    )


def near_image(position, image, reach: float):
    """(N,) bool: within ``reach`` of every plane of ``image`` (on the fluid side or beyond)."""
    near = jnp.ones(position.shape[0], bool)
    for axis, plane, side in image:
        near &= side * (position[:, axis] - plane) < reach
    return near


def ghost_parents(config: Config, position):
    """(parents (G,) int32, valid (G,) bool, flags): the fluid particle behind each ghost
    slot, image by image; valid marks parents within the list cutoff of the image's
    planes. flags has GHOST_OVERFLOW if an image has more such parents than slots."""
    parents, valid, flags = [], [], jnp.zeros((), jnp.int32)
    n = position.shape[0]
    for image, cap in zip(config.images, config.ghost_caps, strict=True):
        near = near_image(position, image, config.r_list)
        if cap >= n:
            order = jnp.arange(n, dtype=jnp.int32)
        else:  # near particles first (stable), then far ones as padding
            order = stable_order(~near, 2)[:cap]
            flags |= jnp.where(jnp.sum(near) > cap, GHOST_OVERFLOW, 0)
        parents.append(order)
        valid.append(near[order])
    if not parents:
        return jnp.zeros(0, jnp.int32), jnp.zeros(0, bool), flags
    return jnp.concatenate(parents), jnp.concatenate(valid), flags


def mirror(position, velocity, image):
    """Apply an image's reflections: x_i -> 2 plane - x_i and v_i -> -v_i per plane."""
    for axis, plane, _ in image:
        position = position.at[:, axis].set(2.0 * plane - position[:, axis])
        velocity = velocity.at[:, axis].set(-velocity[:, axis])
    return position, velocity


def _ghost_density(config: Config, rho, y_parent, y_ghost):
    """Density whose Tait pressure is the parent's plus rho0 g (y_parent - y_ghost)."""
    ratio = (rho / config.rho0) ** config.gamma + config.rho0 * config.g * (
        y_parent - y_ghost
    ) / config.B
    return config.rho0 * jnp.maximum(ratio, 1e-6) ** (1.0 / config.gamma)


def _slices(config: Config):
    """(start, stop) of each image's slots in the ghost part of the point array."""
    edges = np.cumsum((0,) + tuple(config.ghost_caps))
    return list(zip(edges[:-1], edges[1:], strict=True))


def extend(config: Config, state: State, walls, ghosts, *, solid=None):
    """Positions (P, d), velocities (P, d) and densities (P,) of all points.

    walls: (Nw + Ns, d) wall-particle positions, the obstacles' last; wall velocity is
    zero and wall density rho0. ghosts: (G,) parent index of each ghost slot
    (Table.ghosts). solid: (index, mask) of the obstacles' fluid partners
    (Table.solid_index, solid_mask), for their extrapolated densities (None: rho0).
    """
    mk = walls[: config.n_wall]
    pos = [state.position, mk]
    vel = [state.velocity, jnp.zeros_like(mk)]
    rho = [state.density, jnp.full(config.n_wall, config.rho0, state.density.dtype)]
    for image, (a, b) in zip(config.images, _slices(config), strict=True):
        idx = ghosts[a:b]
        p, u, r = ghosts_of(config, image, position=state.position[idx],
                            velocity=state.velocity[idx], density=state.density[idx])  # fmt: skip
        pos.append(p)
        vel.append(u)
        rho.append(r)
    if config.n_solid:
        solids = walls[config.n_wall :]
        pos.append(solids)
        vel.append(jnp.zeros_like(solids))
        if solid is None:
            rho.append(jnp.full(config.n_solid, config.rho0, state.density.dtype))
        else:
            rho.append(solid_density(config, state, solids, index=solid[0], mask=solid[1]))
    return jnp.concatenate(pos), jnp.concatenate(vel), jnp.concatenate(rho)


def _solid_pairs(config: Config, state: State, solids, *, index, mask):
    """r_sf (Ns, K, d), rho_f (Ns, K) and W_sf (Ns, K) of the obstacles' particles at
    ``solids`` and their fluid partners (index, mask: (Ns, K) into the point array)."""
    idx = jnp.where(mask, index, 0)  # padding repeats the query's own index
    r = solids[:, None, :] - state.position[idx]
    dist = jnp.sqrt(jnp.where(mask, jnp.sum(r * r, axis=-1), 1.0))
    w = jnp.where(mask, cubic_spline(dist / config.h, config.h, config.dim), 0.0)
    return r, state.density[idx], w


def solid_density(config: Config, state: State, solids, *, index, mask, offset=None):
    """Densities (Ns,) of the obstacles' particles at ``solids`` (Ns, d), from their
    fluid partners (index, mask: (Ns, K) into the point array, whose fluid part is
    ``state``). Physics.obstacle 'extrapolated': the Tait density of the pressure
    extrapolated from them, rho0 where no fluid is within 2h; 'summation': c_s plus
    their kernel sum, at least rho0, with c_s from ``offset`` (Ns,) or, by default,
    Config.solid_offset (the offsets of all the obstacles' particles)."""
    r, rho_f, w = _solid_pairs(config, state, solids, index=index, mask=mask)
    if config.physics.obstacle == "summation":
        c = jnp.asarray(config.solid_offset if offset is None else offset, w.dtype)
        return jnp.maximum(c + config.mass * jnp.sum(w, axis=1), config.rho0)
    from jaxsph.physics import pressure  # physics imports this module

    p_f = pressure(config, rho_f)
    if config.physics.gravity:  # g . r_sf with g = -g e_y
        p_f = p_f - rho_f * config.g * r[..., 1]
    total = jnp.sum(w, axis=1)
    wet = total > 0.0
    p_s = jnp.where(wet, jnp.sum(w * p_f, axis=1) / jnp.where(wet, total, 1.0), 0.0)
    ratio = jnp.maximum(1.0 + p_s / config.B, 1e-6)
    return config.rho0 * ratio ** (1.0 / config.gamma)


def summation_offsets(config: Config, state: State, walls) -> tuple[float, ...]:
    """Config.solid_offset for Physics.obstacle 'summation' at ``state``: per obstacle
    particle, c_s = rho_e - m sum_f W_sf where fluid is within 2h of it (it then reads
    rho_e, the extrapolated density at ``state``), else rho0 - m S_s (a full lattice
    would read rho0; S_s its lattice_support)."""
    from jaxsph.integrate import neighbor_table

    cfg = config.replace(physics=dataclasses.replace(config.physics, obstacle="extrapolated"),
                         solid_offset=())  # fmt: skip

    def offsets(state, walls):
        table = neighbor_table(cfg, state, walls)
        solids, index, mask = walls[cfg.n_wall :], table.solid_index, table.solid_mask
        rho_e = solid_density(cfg, state, solids, index=index, mask=mask)
        total = jnp.sum(_solid_pairs(cfg, state, solids, index=index, mask=mask)[2], axis=1)
        full = lattice_support(cfg, solids)
        return rho_e - cfg.mass * jnp.where(total > 0.0, total, full)

    return tuple(float(v) for v in np.asarray(jax.jit(offsets)(state, walls), np.float64))


def lattice_support(config: Config, solids):
    """S_s (Ns,) in 1/m^d: the sum of W over the lattice sites within 2h of each
    obstacle particle at ``solids`` (Ns, d), on the fluid's lattice, that fluid could
    fill: on the fluid side of every mirror plane and outside every obstacle."""
    n = int(np.floor(2.0 * config.h / config.dx))
    steps = np.arange(-n, n + 1)
    k = np.stack(np.meshgrid(*[steps] * config.dim, indexing="ij"), axis=-1)
    k = k.reshape(-1, config.dim)  # lattice steps
    q = np.linalg.norm(k, axis=1) * config.dx / config.h
    k, q = k[q < 2.0], q[q < 2.0]
    w = cubic_spline(jnp.asarray(q, solids.dtype), config.h, config.dim)
    sites = solids[:, None, :] + jnp.asarray(k * config.dx, solids.dtype)[None]  # (Ns, S, d)
    fill = jnp.ones(sites.shape[:2], bool)
    for axis, plane, side in config.planes:
        fill &= side * (sites[..., axis] - plane) > 0.0
    for lo, hi in config.obstacles:
        inside = (sites > jnp.asarray(lo, sites.dtype)) & (sites < jnp.asarray(hi, sites.dtype))
        fill &= ~jnp.all(inside, axis=-1)
    return jnp.sum(jnp.where(fill, w[None, :], 0.0), axis=1)


def ghosts_of(config: Config, image, *, position, velocity, density):
    """The ghosts through ``image`` of fluid particles (n, d), (n, d), (n,): their
    positions and velocities (``mirror``) and densities, whose pressure across a face
    normal to gravity is the parent's plus rho0 g (y_parent - y_ghost)."""
    p, u = mirror(position, velocity, image)
    if config.physics.gravity and any(axis == 1 for axis, _, _ in image):
        density = _ghost_density(config, density, position[:, 1], p[:, 1])
    return p, u, density


def no_slip_flips(config: Config) -> tuple[tuple[tuple[int, int], ...], ...]:
    """Per velocity component, the point-index ranges [start, stop) whose velocity as a
    wall at rest sees it (Physics.wall_shear) is minus the mirrored one (extend).

    Through a no-slip face (Config.no_slip) an image reverses every component of its
    parent's velocity, through a slip plane only the normal one; the mirror reverses
    the normal component of every plane. So with A the image's no-slip planes,
    component i flips against the mirror when |A| - [a plane of A is normal to i] is
    odd. Adjacent image blocks are merged, so a table slot needs a few comparisons of
    its index instead of a second gather of the partners' velocities.
    """
    base = config.n_fluid + config.n_wall
    flips = []
    for i in range(config.dim):
        ranges: list[tuple[int, int]] = []
        for image, (a, b) in zip(config.images, _slices(config), strict=True):
            no_slip = [plane for plane in image if tuple(plane) in config.no_slip]
            normal = sum(plane[0] == i for plane in no_slip)
            if (len(no_slip) - normal) % 2 == 0 or a == b:
                continue
            if ranges and ranges[-1][1] == base + a:
                ranges[-1] = (ranges[-1][0], int(base + b))
            else:
                ranges.append((int(base + a), int(base + b)))
        flips.append(tuple(ranges))
    return tuple(flips)


def table_points(config: Config, state: State, walls):
    """What a table build needs: (points (P, d), active (P,) bool or None, ghosts (G,),
    flags). Ghost slots are filled from ``state`` (ghost_parents); slots beyond an
    image's near particles are inactive, to be kept out of the cell list, and so are
    the wall particles, which have a table of their own (neighbors.build_wall_table)."""
    ghosts, valid, flags = ghost_parents(config, state.position)
    points, _, _ = extend(config, state, walls, ghosts)
    active = None
    if config.n_ghost or config.n_wall or config.n_solid:
        parts = [jnp.ones(config.n_fluid, bool), jnp.zeros(config.n_wall, bool), valid,
                 jnp.ones(config.n_solid, bool)]  # fmt: skip
        active = jnp.concatenate(parts)
    return points, active, ghosts, flags


def extend_scalar(config: Config, fluid_values, ghosts, *, wall_value: float = 0.0):
    """A per-particle scalar (Nf,) extended to all points: walls (and obstacles) get
    ``wall_value``, ghosts their parent's value."""
    parts = [fluid_values, jnp.full(config.n_wall, wall_value, fluid_values.dtype)]
    solid = [jnp.full(config.n_solid, wall_value, fluid_values.dtype)]
    return jnp.concatenate(parts + [fluid_values[ghosts]] + solid)


def reflect_into_fluid_side(config: Config, state: State) -> State:
    """Specular reflection of any particle that stepped through a mirror plane or into
    an obstacle box; a scene with neither gets its state back unchanged (nothing is
    traced).

    Ghosts repel an approaching particle only through pressure, which is weak in a thin
    splash; a face is impermeable, so a crossing (rare; the wall particles and the ghost
    pressure act first) is undone here.
    """
    x, v = state.position, state.velocity
    for lo, hi in config.obstacles:
        x, v = _reflect_out_of_box(config, x, v, lo, hi)
    for axis, plane, side in config.planes:
        xa, va = x[:, axis], v[:, axis]
        out = side * (xa - plane) < 0.0
        x = x.at[:, axis].set(jnp.where(out, 2.0 * plane - xa, xa))
        v = v.at[:, axis].set(jnp.where(out, -va, va))
    return state._replace(position=x, velocity=v)


def _reflect_out_of_box(config: Config, x, v, lo, hi):
    """Specular reflection, through its nearest face open to the fluid (not one on a
    mirror plane), of any particle inside the obstacle box [lo, hi]: the obstacle's
    pressure acts first, but a fast thin jet at coarse resolution can step into it."""
    d = config.dim
    faces = [(a, lo[a], -1) for a in range(d)] + [(a, hi[a], 1) for a in range(d)]
    on_plane = {(a, p) for a, p, _ in config.planes}
    inside = jnp.all((x > jnp.asarray(lo, x.dtype)) & (x < jnp.asarray(hi, x.dtype)), axis=1)
    depth = jnp.stack([jnp.where((a, p) in on_plane, jnp.inf, s * (p - x[:, a]))
                       for a, p, s in faces], axis=1)  # fmt: skip
    nearest = jnp.argmin(depth, axis=1)
    for j, (a, p, _) in enumerate(faces):
        hit = inside & (nearest == j)
        x = x.at[:, a].set(jnp.where(hit, 2.0 * p - x[:, a], x[:, a]))
        v = v.at[:, a].set(jnp.where(hit, -v[:, a], v[:, a]))
    return x, v


def wall_coefficient(config: Config, wall_k, r2, q, is_wall, *, beta: float | None = None):
    """Monaghan-Kajtar repulsion per pair as a coefficient of r_ak, (N, K) in 1/s^2.

    f_ak = (K / beta) r_ak / |r_ak|^2 W_MK(q) 2 m_k / (m_a + m_k), with equal fluid and
    wall masses so the mass factor is 1; the force is this coefficient times r_ak.
    beta: dx over the partners' spacing (default Config.wall_beta, the tank's wall
    particles; 1 for an obstacle's). q = |r_ak| / h and W_MK reaches 2h, unless
    config.wall_reach sets a shorter reach (then q is scaled so W_MK ends there). r2
    (N, K) made safe by the caller (no zeros), is_wall (N, K) bool.
    """
    if config.wall_reach is not None:
        q = q * (2.0 * config.h / config.wall_reach)
    beta = config.wall_beta if beta is None else beta
    return jnp.where(is_wall, wendland_wall(q) / r2, 0.0) * (wall_k / beta)


def wall_line(a, b, spacing: float) -> np.ndarray:
    """Points from a to b (inclusive) at about ``spacing``; a, b are coordinate tuples."""
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    n = max(int(round(np.linalg.norm(b - a) / spacing)), 1)
    t = np.linspace(0.0, 1.0, n + 1)
    return a[None, :] + t[:, None] * (b - a)[None, :]
