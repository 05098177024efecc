"""Small scenes with known answers, for verification.

* ``taylor_green``: a Taylor-Green vortex in a square box of perfect-slip walls. The
  walls are mirror planes (the four edges and the four corner images), and the mode
  u = U sin(kx) cos(ky), v = -U cos(kx) sin(ky), k = pi / side, satisfies slip at all
  four, so the kinetic energy decays as exp(-4 nu k^2 t).
* ``fluid_blob``: a square of fluid in free space, no walls, no gravity, with random
  velocities: total momentum must stay constant to round-off.
"""

from __future__ import annotations

import math

import numpy as np

from jaxsph.scenes.base import Scene, assemble, check_dtype, lattice
from jaxsph.state import Physics


def taylor_green(
    *,
    n: int = 24,
    side: float = 1.0,
    speed: float = 1.0,
    nu: float = 0.02,
    mach: float = 0.1,
    physics: Physics | None = None,
    precision: str = "float64",
    params: dict | None = None,
) -> Scene:
    """Taylor-Green vortex on an n x n lattice in a slip box of the given side (m)."""
    dtype = check_dtype(precision)
    dx = side / n
    x = lattice((n, n), dx)
    k = math.pi / side
    vel = speed * np.column_stack(
        [np.sin(k * x[:, 0]) * np.cos(k * x[:, 1]), -np.cos(k * x[:, 0]) * np.sin(k * x[:, 1])]
    )
    phys = physics or Physics(
        viscosity="pi", visc_pairs="all", xsph=False, les=False, wall_friction=False, gravity=False
    )
    planes = ((0, 0.0, 1), (0, side, -1), (1, 0.0, 1), (1, side, -1))
    # Start from the vortex's own pressure, p = rho U^2 / 4 (cos 2kx + cos 2ky), so no
    # acoustic transient is launched; densities from the Tait EOS.
    c0 = speed / mach
    p0 = 1000.0 * speed**2 / 4.0 * (np.cos(2 * k * x[:, 0]) + np.cos(2 * k * x[:, 1]))
    rho = 1000.0 * (1.0 + 7.0 * p0 / (1000.0 * c0**2)) ** (1.0 / 7.0)
    margin = 1.5 * side
    p = dict(nu=nu)
    p.update(params or {})
    return assemble(
        fluid=x,
        velocity=vel,
        density=rho,
        walls=np.zeros((0, 2)),
        dx=dx,
        rho0=1000.0,
        c0=c0,
        dt=None,
        physics=phys,
        box_lo=[-margin + side / 2] * 2,
        box_hi=[margin + side / 2] * 2,
        v_scale=speed,
        planes=planes,
        dtype=dtype,
        params=p,
        meta=dict(scene="taylor-green", k=k, side=side, speed=speed),
    )


def fluid_blob(
    *,
    n: int = 12,
    dim: int = 2,
    dx: float = 0.01,
    speed: float = 0.5,
    physics: Physics | None = None,
    precision: str = "float64",
    seed: int = 0,
    params: dict | None = None,
) -> Scene:
    """n^dim particles in free space with random velocities of order ``speed``."""
    dtype = check_dtype(precision)
    rng = np.random.default_rng(seed)
    x = lattice((n,) * dim, dx) + 0.1 * dx * rng.standard_normal((n**dim, dim))
    vel = speed * rng.standard_normal((n**dim, dim))
    rho = 1000.0 * (1.0 + 0.005 * rng.standard_normal(n**dim))
    phys = physics or Physics(gravity=False, wall_friction=False)
    side = n * dx
    return assemble(
        fluid=x,
        velocity=vel,
        density=rho,
        walls=np.zeros((0, dim)),
        dx=dx,
        rho0=1000.0,
        c0=20.0 * speed,
        dt=None,
        physics=phys,
        box_lo=[-side] * dim,
        box_hi=[2 * side] * dim,
        v_scale=3.0 * speed,
        dtype=dtype,
        params=params,
        meta=dict(scene="blob"),
    )
