"""Gauges: time series that a run records beside its frames (gauges/NAME in the HDF5
file, RunResult.gauges), declared in a case file's [gauges] table or in Python with
``Scene.with_gauges``.

* ``Pressure``: the kernel-interpolated pressure at a point,
  p(x) = sum_b V_b p_b W(x - x_b) / sum_b V_b W(x - x_b), V_b = m / rho_b (Shepard's
  normalisation). The sums run over the fluid and its mirror ghosts (boundary.py), the
  points the solver itself sees across the tank faces: a ghost carries its parent's
  pressure, plus rho0 g (y_parent - y_ghost) through the bed. So a gauge on a face
  reads the pressure the face carries, without the bias of a kernel cut in half there.
  The obstacles' particles within 2h enter with the pressure the solver gives them
  (boundary.solid_density). The Monaghan-Kajtar wall particles carry no pressure and
  are left out. A dry gauge (no fluid within 2h) reads 0.
* ``Height``: the free-surface height above a point on a vertical line. The kernel
  sum phi(y) = sum_b V_b W(x - x_b) (over fluid, ghosts and obstacles, so phi = 1 inside
  the water also beside a face; the line starts on the surface it stands on) is
  sampled every dx / 2 up the line from the point to ``top``; the height is where phi
  last falls through 1/2, interpolated between samples, minus the point's y. A uniform
  half-space gives phi = 1/2 exactly at its surface; a lone droplet, whose own phi is
  below 1/2 (0.27 in 2D at h = 1.3 dx), is not counted.
* ``Front``: the surge front along an axis (jaxsph.observables): the soft maximum, the
  leading particle or the count-th particle of direction * x_axis, plus dx / 2, so the
  leading particle's face of a lattice reads where the face is; the soft maximum lies
  dx e^(-1/tau_dx) / (1 - e^(-1/tau_dx)) behind it there (0.157 dx at tau_dx = 0.5).
"""

from __future__ import annotations

import dataclasses
import math
import re
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from jaxsph import boundary
from jaxsph.kernel import cubic_spline
from jaxsph.observables import FRONTS, soft_max
from jaxsph.physics import pressure
from jaxsph.state import Config, State

KINDS = ("pressure", "height", "front")
#: The surface is where the kernel sum falls through this fraction of full water.
SURFACE_PHI = 0.5

#: The unit of each gauge kind's value.
UNITS = {"pressure": "Pa", "height": "m", "front": "m"}


def _near(config: Config, point, *, reach: float, free_axes=()):
    """The images whose every plane is within ``reach`` of ``point`` (axes in
    free_axes count as near: the gauge spans them)."""
    keep = []
    for image in config.images:
        if all(a in free_axes or abs(point[a] - plane) < reach for a, plane, _ in image):
            keep.append(image)
    return keep


def _points(config: Config, state: State, *, images, solids=(), solid_index=()):
    """Positions (P, d) and densities (P,) of the fluid, its ghosts through ``images``
    and the obstacles' particles at ``solids`` (their densities, as boundary.solid_density
    gives them; ``solid_index`` their indices among the obstacles' particles, which pick
    their Config.solid_offset under Physics.obstacle 'summation')."""
    pos, rho = [state.position], [state.density]
    for image in images:
        p, _, r = boundary.ghosts_of(config, image, position=state.position,
                                     velocity=state.velocity, density=state.density)  # fmt: skip
        pos.append(p)
        rho.append(r)
    if solids:
        x_s = jnp.asarray(solids, state.position.dtype)
        r2 = jnp.sum((x_s[:, None, :] - state.position[None, :, :]) ** 2, axis=-1)
        index = jnp.broadcast_to(jnp.arange(config.n_fluid), r2.shape)
        offset = np.asarray(config.solid_offset)[list(solid_index)] if config.solid_offset else ()
        rho_s = boundary.solid_density(config, state, x_s, index=index,
                                       mask=r2 < (2.0 * config.h) ** 2, offset=offset)  # fmt: skip
        pos.append(x_s)
        rho.append(rho_s)
    return jnp.concatenate(pos), jnp.concatenate(rho)


def _kernel(config: Config, *, samples, points):
    """W(|s - x_b|) (S, P) between sample points (S, d) and points (P, d), 1/m^d."""
    r2 = jnp.sum((samples[:, None, :] - points[None, :, :]) ** 2, axis=-1)
    r = jnp.sqrt(jnp.maximum(r2, 1e-30))  # never sqrt(0): gradients stay finite
    return cubic_spline(r / config.h, config.h, config.dim)


@dataclasses.dataclass(frozen=True)
class Pressure:
    """Kernel-interpolated pressure (Pa) at ``position`` (d,) m."""

    name: str
    position: tuple[float, ...]
    solids: tuple = ()  # the obstacles' particles within 2h (filled in by check)
    solid_index: tuple = ()  # their indices among the obstacles' particles (check)
    kind: ClassVar[str] = "pressure"

    def __call__(self, config: Config, state: State):
        images = _near(config, self.position, reach=2.0 * config.h)
        x, rho = _points(config, state, images=images, solids=self.solids,
                         solid_index=self.solid_index)  # fmt: skip
        point = jnp.asarray(self.position, x.dtype)[None]
        vw = _kernel(config, samples=point, points=x)[0] * config.mass / rho
        total = jnp.sum(vw)
        dry = total <= 0.0
        return jnp.where(dry, 0.0, jnp.sum(vw * pressure(config, rho)) / jnp.where(dry, 1, total))

    def attrs(self) -> dict:
        return {}


@dataclasses.dataclass(frozen=True)
class Height:
    """Free-surface height (m) above ``position`` (d,) m, the vertical line sampled up
    to y = ``top`` (m; None: the scene's tank height, filled in by check)."""

    name: str
    position: tuple[float, ...]
    top: float | None = None
    solids: tuple = ()  # the obstacles' particles within 2h of the line (check)
    solid_index: tuple = ()  # their indices among the obstacles' particles (check)
    kind: ClassVar[str] = "height"

    def __call__(self, config: Config, state: State):
        y0 = self.position[1]
        ds = 0.5 * config.dx
        n = max(2, math.ceil((self.top - y0) / ds) + 1)
        images = _near(config, self.position, reach=2.0 * config.h, free_axes=(1,))
        x, rho = _points(config, state, images=images, solids=self.solids,
                         solid_index=self.solid_index)  # fmt: skip
        ys = y0 + ds * jnp.arange(n, dtype=x.dtype)
        base = jnp.asarray(self.position, x.dtype)
        samples = jnp.broadcast_to(base, (n, config.dim)).at[:, 1].set(ys)
        phi = _kernel(config, samples=samples, points=x) @ (config.mass / rho)
        wet = phi >= SURFACE_PHI
        k = jnp.max(jnp.where(wet, jnp.arange(n), -1))
        lo, hi = phi[jnp.clip(k, 0, n - 1)], phi[jnp.clip(k + 1, 0, n - 1)]
        frac = jnp.clip((lo - SURFACE_PHI) / jnp.where(lo > hi, lo - hi, 1.0), 0.0, 1.0)
        height = ds * (k + jnp.where(k < n - 1, frac, 0.0))
        return jnp.where(k < 0, 0.0, height)

    def attrs(self) -> dict:
        return {"top": self.top}


@dataclasses.dataclass(frozen=True)
class Front:
    """Surge front (m) along ``axis`` (0, 1, 2 for x, y, z) in ``direction`` (+1: the
    largest coordinate, -1: the smallest): definition 'soft' (observables.soft_max at
    tau_dx dx), 'max' (the leading particle) or 'quantile' (the ``count``-th), plus
    dx / 2 in the direction of travel."""

    name: str
    axis: int = 0
    direction: int = 1
    definition: str = "soft"
    tau_dx: float = 0.5
    count: int = 0
    kind: ClassVar[str] = "front"

    @property
    def position(self) -> tuple[float, ...]:
        """The unit vector along which the front travels (the HDF5 ``position``)."""
        return tuple(float(self.direction) if a == self.axis else 0.0 for a in range(3))

    def __call__(self, config: Config, state: State):
        u = self.direction * state.position[:, self.axis]
        if self.definition == "max" or (self.definition == "soft" and self.tau_dx <= 0):
            lead = jnp.max(u)
        elif self.definition == "quantile":
            lead = jax.lax.top_k(u, self.count)[0][-1]
        else:
            lead = soft_max(u, self.tau_dx * config.dx)
        return self.direction * (lead + 0.5 * config.dx)

    def attrs(self) -> dict:
        return dict(axis=self.axis, direction=self.direction, definition=self.definition,
                    tau_dx=self.tau_dx, count=self.count)  # fmt: skip


Gauge = Pressure | Height | Front


def evaluate(config: Config, state: State, *, gauges):
    """Every gauge's value at ``state``: (G,) in the state's dtype (Pa or m)."""
    if not gauges:
        return jnp.zeros(0, state.position.dtype)
    return jnp.stack([jnp.asarray(g(config, state), state.position.dtype) for g in gauges])


def _solids_near(scene, gauge) -> tuple[tuple, tuple]:
    """The obstacles' particles within 2h of a pressure gauge's point, or of a height
    gauge's line, as a tuple of points (static: obstacles do not move), and their
    indices among the obstacles' particles (so that a gauge reads the offsets of the
    config it is evaluated with, a settled one's too)."""
    c = scene.config
    if not c.n_solid:
        return (), ()
    x = np.asarray(scene.walls)[c.n_wall :]
    d = x - np.asarray(gauge.position)
    reach = 2.0 * c.h
    if isinstance(gauge, Height):  # the distance to the segment from the point to top
        d[:, 1] = np.maximum(d[:, 1] - (gauge.top - gauge.position[1]), np.minimum(d[:, 1], 0))
    near = np.sum(d * d, axis=1) < reach * reach
    index = tuple(int(i) for i in np.flatnonzero(near))
    return tuple(tuple(float(v) for v in p) for p in x[near]), index


def check(gauges, scene) -> tuple:
    """The gauges, checked against ``scene`` (ValueError naming the gauge): names of
    letters, digits, '_' and '-', each once; points of the scene's dimension; a front
    on one of its axes. A Height without ``top`` gets the tank height."""
    out, seen = [], set()
    dim = scene.config.dim
    for g in gauges:
        if not isinstance(g, Pressure | Height | Front):
            raise ValueError(f"not a gauge: {g!r}")
        if not re.fullmatch(r"[A-Za-z0-9_-]+", g.name or ""):
            raise ValueError(f"gauge name {g.name!r}: use letters, digits, '_' and '-'")
        if g.name in seen:
            raise ValueError(f"gauge name {g.name!r} is used twice")
        seen.add(g.name)
        if isinstance(g, Front):
            if g.axis not in range(dim) or g.direction not in (1, -1):
                raise ValueError(f"gauge {g.name}: a front runs along axis 0 to {dim - 1}, "
                                 "in direction 1 or -1")  # fmt: skip
            if g.definition not in FRONTS:
                raise ValueError(f"gauge {g.name}: definition must be one of {', '.join(FRONTS)}")
            if g.definition == "quantile" and not 1 <= g.count <= scene.config.n_fluid:
                raise ValueError(f"gauge {g.name}: a quantile front needs 1 <= count <= "
                                 f"{scene.config.n_fluid} particles")  # fmt: skip
        else:
            if len(g.position) != dim:
                raise ValueError(f"gauge {g.name}: position must have {dim} coordinates")
            g = dataclasses.replace(g, position=tuple(float(v) for v in g.position))
        if isinstance(g, Height):
            top = scene.meta.get("tank_height") if g.top is None else g.top
            if top is None or not top > g.position[1]:
                raise ValueError(f"gauge {g.name}: give a top above the gauge's y")
            g = dataclasses.replace(g, top=float(top))
        if isinstance(g, Pressure | Height):
            solids, index = _solids_near(scene, g)
            g = dataclasses.replace(g, solids=solids, solid_index=index)
        out.append(g)
    return tuple(out)
