"""Boundary models: fixed wall particles (Monaghan & Kajtar 2009) and perfect-slip
mirror planes (the front and back walls of the paper's 3D slab).

The point array that the neighbour list sees is laid out as

    [fluid (Nf) | wall (Nw) | ghosts of image 0 (Nf) | ghosts of image 1 (Nf) | ...]

A ghost is the mirror image of a fluid particle across a slip plane (or across two, at
a corner), with the normal velocity components reversed and the same density; it takes
part in every fluid sum, so the plane is impermeable and exerts no tangential stress.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxsph.kernel import wendland_wall
from jaxsph.state import Config, State

FLUID, WALL, GHOST = 0, 1, 2


def point_kinds(config: Config) -> np.ndarray:
    """Kind (FLUID, WALL, GHOST) of every entry of the point array, as a numpy constant."""
    return np.concatenate(
        [
            np.full(config.n_fluid, FLUID, np.int8),
            np.full(config.n_wall, WALL, np.int8),
            np.full(config.n_ghost, GHOST, np.int8),
        ]
    )


def mirror(position, velocity, image):
    """Apply an image's reflections: x_i -> 2 plane - x_i and v_i -> -v_i per (axis, plane)."""
    for axis, plane in image:
        position = position.at[:, axis].set(2.0 * plane - position[:, axis])
        velocity = velocity.at[:, axis].set(-velocity[:, axis])
    return position, velocity


def extend(config: Config, state: State, walls):
    """Positions (P, d), velocities (P, d) and densities (P,) of all points.

    walls: (Nw, d) wall-particle positions; wall velocity is zero and wall density rho0.
    """
    pos = [state.position, walls]
    vel = [state.velocity, jnp.zeros_like(walls)]
    rho = [state.density, jnp.full(walls.shape[0], config.rho0, state.density.dtype)]
    for image in config.images:
        p, v = mirror(state.position, state.velocity, image)
        pos.append(p)
        vel.append(v)
        rho.append(state.density)
    return jnp.concatenate(pos), jnp.concatenate(vel), jnp.concatenate(rho)


def slip_bounds(config: Config) -> dict[int, tuple[float, float]]:
    """{axis: (lo, hi)} of the slip planes; the fluid lies between each pair."""
    planes: dict[int, list[float]] = {}
    for image in config.images:
        if len(image) == 1:
            axis, plane = image[0]
            planes.setdefault(axis, []).append(plane)
    return {a: (min(p), max(p)) for a, p in planes.items() if len(p) == 2}


def reflect_into_slip_box(config: Config, state: State) -> State:
    """Specular reflection of any particle that stepped through a slip plane.

    The mirror ghosts repel a particle only through pressure, which vanishes at a free
    surface; a perfect-slip wall is also impermeable, so a crossing is undone here.
    """
    x, v = state.position, state.velocity
    for axis, (lo, hi) in slip_bounds(config).items():
        xa, va = x[:, axis], v[:, axis]
        below, above = xa < lo, xa > hi
        xa = jnp.where(below, 2.0 * lo - xa, jnp.where(above, 2.0 * hi - xa, xa))
        va = jnp.where(below | above, -va, va)
        x, v = x.at[:, axis].set(xa), v.at[:, axis].set(va)
    return state._replace(position=x, velocity=v)


def extend_scalar(config: Config, fluid_values, wall_value: float = 0.0):
    """A per-particle scalar (Nf,) extended to all points: walls get ``wall_value``,
    ghosts their parent's value."""
    parts = [fluid_values, jnp.full(config.n_wall, wall_value, fluid_values.dtype)]
    parts += [fluid_values] * len(config.images)
    return jnp.concatenate(parts)


def wall_coefficient(config: Config, wall_k, r2, q, is_wall):
    """Monaghan-Kajtar repulsion per pair as a coefficient of r_ak, (N, K) in 1/s^2.

    f_ak = (K / beta) r_ak / |r_ak|^2 W_MK(q) 2 m_k / (m_a + m_k), with equal fluid and
    wall masses so the mass factor is 1; the force is this coefficient times r_ak.
    r2 (N, K) made safe by the caller (no zeros), is_wall (N, K) bool.
    """
    return jnp.where(is_wall, wendland_wall(q) / r2, 0.0) * (wall_k / config.wall_beta)


def wall_line(a, b, spacing: float) -> np.ndarray:
    """Points from a to b (inclusive) at about ``spacing``; a, b are coordinate tuples."""
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    n = max(int(round(np.linalg.norm(b - a) / spacing)), 1)
    t = np.linspace(0.0, 1.0, n + 1)
    return a[None, :] + t[:, None] * (b - a)[None, :]
