"""A box tank with mirror-plane walls holding blocks of water: the builder behind the
dam break, the still tank and the case files (jaxsph.casefile).

Axes: x along the tank (its faces ``left`` at x = 0 and ``right`` at x = length), y up
(``bottom`` at y = 0, ``top`` open at y = height), and in 3D z across it (``front`` at
z = 0 and ``back`` at z = width). A ``no-slip`` face is a mirror plane (its ghosts carry
the water's pressure; boundary.py) that is also listed in Config.no_slip and is lined
with Monaghan-Kajtar wall particles for friction and as a backstop; a ``slip`` face is
the mirror plane alone. Across z the faces are slip planes only: the wall particles of
the other faces are repeated beyond them, so a particle near a slip plane sees walls
that are symmetric in z.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from jaxsph.boundary import wall_line
from jaxsph.scenes.base import (
    H_OVER_DX,
    Scene,
    assemble,
    check_dtype,
    hydrostatic_density,
    lattice,
    speed_of_sound,
)
from jaxsph.state import MODEL_PARAMS, preset

# [decision] Wall particles stand dx/2 behind the inner face, so the first fluid layer
# (at dx/2 in front of it) starts one dx from the wall line, near where the repulsion
# balances the hydrostatic load; the front is measured from the inner face.
WALL_OFFSET = 0.5
# [decision] With mirror walls the tank faces carry the water by the ghosts' pressure;
# the wall particles stay for friction and as a backstop against impacts. The backstop
# keeps the K that alone would carry the column (mirror_walls=False, the
# Monaghan-Kajtar-only boundary, which cannot hold a tank at rest: see README) but
# reaches only WALL_REACH dx, the rest stand-off, so it is silent in still water.
WALL_REACH = 1.0
#: The faces of the tank, and the kinds each one can be.
FACES = {
    "left": ("no-slip", "slip"),
    "right": ("no-slip", "slip"),
    "bottom": ("no-slip", "slip"),
    "top": ("open",),
    "front": ("slip",),
    "back": ("slip",),
}
#: The faces of a 2D tank; a 3D tank has front and back as well.
FACES_2D = ("left", "right", "bottom", "top")
#: The paper's tank: no-slip walls on three sides, open at the top (and, in 3D, the
#: slab between slip planes).
CLOSED = {"left": "no-slip", "right": "no-slip", "bottom": "no-slip", "top": "open",
          "front": "slip", "back": "slip"}  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Block:
    """A block of water on a lattice of spacing dx: lower corner ``lo`` and ``size``
    (d,) in m, each size a whole number of dx. At rest, with the hydrostatic pressure
    rho0 g (top - y) of its own free surface at top = lo_y + size_y."""

    lo: tuple[float, ...]
    size: tuple[float, ...]

    @property
    def top(self) -> float:
        return self.lo[1] + self.size[1]

    def counts(self, dx: float) -> tuple[int, ...]:
        return tuple(int(round(s / dx)) for s in self.size)

    def points(self, dx: float) -> np.ndarray:
        return lattice(self.counts(dx), dx, origin=self.lo)


#: A length within this fraction of dx (of the count, for many dx) of a whole number
#: of dx is taken as that number of dx, so that a size written in metres (0.0292 for
#: 4 dx of 0.0073) fills the lattice exactly.
SNAP_DX = 1.0e-6


class BoxError(ValueError):
    """A box that is not on the lattice or not inside the tank; ``field`` is "size"
    where the size is at fault, "" where the position is."""

    def __init__(self, message: str, field: str = ""):
        super().__init__(message)
        self.field = field


def snap(v: float, dx: float) -> float:
    """v (m) as a whole number of dx where it is one to within SNAP_DX, else unchanged."""
    n = round(v / dx)
    return n * dx if n and abs(v / dx - n) <= SNAP_DX * max(1.0, abs(n)) else v


def lattice_block(lo, size, *, dx: float, extent) -> Block:
    """The box of lower corner ``lo`` and ``size`` (d,) in m as a Block on the lattice of
    spacing dx, snapped to it. BoxError, naming the axis, unless the box lies inside the
    tank (0 to ``extent`` along each axis, m) and each size is a whole number of dx
    (at least one)."""
    size = tuple(snap(float(s), dx) for s in size)
    tol = 1e-9 * max(extent)
    for a, (p, s, top) in enumerate(zip(lo, size, extent, strict=True)):
        if p < -tol or p + s > top + tol:
            raise BoxError(f"spans {'xyz'[a]} from {p:g} to {p + s:g} m, outside the tank "
                           f"(0 to {top:g} m)")  # fmt: skip
    for a, s in enumerate(size):
        n = s / dx
        if abs(n - round(n)) > SNAP_DX * max(1.0, n) or round(n) < 1:
            raise BoxError(
                f"{s:g} m along {'xyz'[a]} is {n:.4g} dx, not a whole number of dx = "
                f"{dx:.6g} m; choose a size or a resolution that divides it", "size"
            )  # fmt: skip
    return Block(lo=tuple(snap(float(v), dx) for v in lo), size=size)


def tank_walls(
    *,
    length: float,
    height: float,
    dx: float,
    beta: float,
    dim: int,
    offset: float,
    z_span=None,
    faces=("bottom", "left", "right"),
):
    """Wall particles at ``offset`` behind the inner faces y = 0, x = 0 and x = length
    (those of them named in ``faces``).

    Spacing dx / beta. In 3D the 2D outline is repeated across z over ``z_span``
    (lo, hi), which should reach 2h + skin beyond the slip planes so that a fluid
    particle near a slip plane sees a wall that is symmetric in z.
    """
    ds = dx / beta
    o = offset
    lines = {
        "bottom": ((-o, -o), (length + o, -o)),
        "left": ((-o, -o + ds), (-o, height)),
        "right": ((length + o, -o + ds), (length + o, height)),
    }
    parts = [wall_line(*lines[f], ds) for f in ("bottom", "left", "right") if f in faces]
    outline = np.concatenate(parts) if parts else np.zeros((0, 2))
    if dim == 2:
        return outline
    # Across the slab the wall layers are dx apart: the fluid has no motion to resolve
    # there, and a denser sheet would only multiply the neighbour count.
    lo, hi = z_span
    nz = int(round((hi - lo) / dx))
    zs = lo + dx * np.arange(nz + 1)
    return np.concatenate([np.column_stack([outline, np.full(len(outline), z)]) for z in zs])


def wall_support(walls: np.ndarray, probe: np.ndarray, h: float, beta: float) -> float:
    """Upward Monaghan-Kajtar acceleration per unit K (1/m) on a fluid particle at ``probe``.

    Sums (1 / beta) r_y / |r|^2 W_MK(|r| / h) over the wall particles; used to pick K
    so that the bottom layer carries the weight of the water column above it.
    """
    r = probe[None, :] - walls
    r2 = np.sum(r * r, axis=1)
    q = np.sqrt(r2) / h
    w = np.where(
        q < 2.0, (1.77 / 32.0) * (1 + 2.5 * q + 2 * q**2) * np.clip(2 - q, 0, None) ** 5, 0
    )
    return float(np.sum(w * r[:, 1] / r2) / beta)


def obstacle_particles(block: Block, *, dx: float, planes, h: float) -> np.ndarray:
    """The particles that fill an obstacle ``block`` (boundary.py, Adami et al. 2012):
    the fluid's lattice inside it, continued through each mirror plane it stands on
    by the kernel's reach 2h, as its mirror image would be, so that fluid near the
    corner sees the obstacle's image beyond the plane too."""
    lo, hi = np.array(block.lo, float), np.array(block.lo, float) + np.array(block.size)
    layers = math.ceil(2.0 * h / dx)
    tol = 1e-9 * max(1.0, float(np.max(np.abs(hi))))
    for axis, plane, side in planes:
        if side > 0 and abs(lo[axis] - plane) <= tol:
            lo[axis] -= layers * dx
        elif side < 0 and abs(hi[axis] - plane) <= tol:
            hi[axis] += layers * dx
    counts = tuple(int(round(n)) for n in (hi - lo) / dx)
    return lattice(counts, dx, origin=lo)


def _outside(points: np.ndarray, obstacles) -> np.ndarray:
    """The points not inside any of the obstacles (Block): water is cut out of them."""
    keep = np.ones(len(points), bool)
    for b in obstacles:
        lo, hi = np.array(b.lo), np.array(b.lo) + np.array(b.size)
        keep &= ~np.all((points > lo) & (points < hi), axis=1)
    return points[keep]


def _is_still(blocks, *, length: float, width: float, dim: int) -> bool:
    """One block on the bed from wall to wall (and across the width in 3D): a level
    layer, with no free face to collapse."""
    if len(blocks) != 1:
        return False
    (b,) = blocks
    spans = [(0, length)] + ([(2, width)] if dim == 3 else [])
    full = all(b.lo[a] == 0.0 and b.size[a] == extent for a, extent in spans)
    return full and b.lo[1] == 0.0


def _wall_k_probe(fluid_parts, *, blocks, dx: float):
    """(probe point, depth): the particle on the bed nearest the middle of the deepest
    block resting on the bed, and that block's depth; with none on the bed, a point dx/2
    above the bed under the middle of the first block, and its top."""
    on_bed = [i for i, b in enumerate(blocks) if b.lo[1] == 0.0]
    if not on_bed:
        b = blocks[0]
        probe = np.array(b.lo, float) + 0.5 * dx
        probe[0] = b.lo[0] + 0.5 * b.counts(dx)[0] * dx
        probe[1] = 0.5 * dx
        return probe, b.top
    i = max(on_bed, key=lambda j: blocks[j].top)
    pts, b = fluid_parts[i], blocks[i]
    middle = b.lo[0] + 0.5 * b.counts(dx)[0] * dx
    return pts[np.argmin(np.abs(pts[:, 0] - middle) + pts[:, 1])], b.top


def tank_scene(
    *,
    scene: str,
    dim: int,
    model: str,
    dx: float,
    length: float,
    height: float,
    width: float = 0.0,
    blocks,
    faces: dict | None = None,
    length_scale: float,
    dt: float | None = None,
    precision: str = "float32",
    physics_overrides: dict | None = None,
    params: dict | None = None,
    stabilise: bool = False,
    mirror_walls: bool = True,
    c0: float | None = None,
    meta: dict | None = None,
    obstacles=(),
) -> Scene:
    """Blocks of water (``Block``) at rest in a tank ``length`` long (x), ``height``
    high (y) and, in 3D, ``width`` wide (z), all in m, on a lattice of spacing dx (m).

    faces: each face's kind (FACES; default CLOSED). mirror_walls=False keeps the wall
    particles alone (every face no-slip, no mirror planes). length_scale: the
    reference length L of the output (meta["L"]). c0: speed of sound in m/s (default
    10 sqrt(2 g H), H the highest fluid top, so B = 200 rho0 g H / gamma). The wall
    constant K is chosen so that the wall particles alone would carry the deepest block
    on the bed. model, stabilise, physics_overrides: state.preset; params: Params
    overrides; dt: s (default: scenes.base.DT_FRACTION of the limit at rest, at most
    1e-4 s). Densities start hydrostatic in each block. obstacles: ``Block`` boxes of
    solid, each a whole number of dx, filled with particles whose density follows
    from the fluid around them (Physics.obstacle, boundary.py), and cut out of the
    blocks of water.
    """
    if dim not in (2, 3):
        raise ValueError(f"dim must be 2 or 3, not {dim}")
    if not dx > 0:
        raise ValueError(f"dx must be positive, not {dx}")
    dtype = check_dtype(precision)
    blocks = tuple(blocks)
    if not blocks:
        raise ValueError("a tank scene needs at least one block of water")
    kinds = {**CLOSED, **(faces or {})}
    for face, kind in kinds.items():
        if kind not in FACES[face]:
            raise ValueError(f"the {face} face cannot be {kind!r}; choose {FACES[face]}")
    overrides = dict(physics_overrides or {})
    if not mirror_walls:
        if any(kinds[f] != "no-slip" for f in ("left", "right", "bottom")):
            raise ValueError("wall particles alone (mirror_walls=False) make no-slip faces only")
        # Physics.wall_shear acts through the faces' mirror ghosts, which wall
        # particles alone do not have.
        if overrides.get("wall_shear"):
            raise ValueError("wall_shear needs mirror walls (mirror_walls=True)")
        overrides["wall_shear"] = False
    physics = preset(model, stabilise=stabilise, **overrides)
    face_planes = {"left": (0, 0.0, 1), "right": (0, length, -1), "bottom": (1, 0.0, 1)}
    sides = ("left", "right", "bottom")
    no_slip = tuple(face_planes[f] for f in sides if kinds[f] == "no-slip") if mirror_walls else ()
    planes = tuple(face_planes[f] for f in sides) if mirror_walls else ()
    h = H_OVER_DX * dx
    z_span = None
    if dim == 3:
        planes += ((2, 0.0, 1), (2, width, -1))
        reach = 2.0 * h + 0.5 * dx
        z_span = (-reach, width + reach)
    parts = [_outside(b.points(dx), obstacles) for b in blocks]
    fluid = np.concatenate(parts)
    top = max(b.top for b in blocks)
    c0 = speed_of_sound(top) if c0 is None else float(c0)
    rho0 = 1000.0
    wall_kw = dict(length=length, height=height, dx=dx, beta=2.0, dim=dim,
                   offset=WALL_OFFSET * dx, z_span=z_span)  # fmt: skip
    walls = tank_walls(**wall_kw, faces=[f for f in sides if kinds[f] == "no-slip"])
    # [decision] K is set so that, at the initial stand-off, the wall carries the weight
    # of the column above a bottom particle: K phi = g depth / dx, phi from wall_support
    # (against the whole outline, whichever faces have walls). Monaghan & Kajtar's
    # K ~ g H0 is the same order (here K is about 1.2 g H0).
    probe, depth = _wall_k_probe(parts, blocks=blocks, dx=dx)
    outline = walls if len(walls) and len(sides) == len(no_slip) else tank_walls(**wall_kw)
    phi = wall_support(outline, probe, h, 2.0)
    params = {"wall_k": 9.81 * depth / (dx * phi), **MODEL_PARAMS[model], **(params or {})}
    density = np.concatenate(
        [
            hydrostatic_density(p[:, 1], depth=b.top, rho0=rho0, c0=c0)
            for p, b in zip(parts, blocks, strict=True)
        ]
    )
    margin = 2.0 * h * 2
    lo = [-margin, -margin] + ([-width - margin] if dim == 3 else [])
    hi = [length + margin, 1.5 * height] + ([2 * width + margin] if dim == 3 else [])
    if _is_still(blocks, length=length, width=width, dim=dim):
        v_scale = 0.2 * math.sqrt(9.81 * top)
    else:  # the speed a fall from the highest top reaches, with a margin
        v_scale = 1.5 * math.sqrt(2.0 * 9.81 * top)
    n = length_scale / dx  # particles across L
    info = dict(
        scene=scene,
        model=model,
        L=float(length_scale),
        H0=top,
        tank_length=length,
        tank_height=height,
        tank_width=width,
        nx=int(round(n)) if abs(n - round(n)) < 1e-9 * n else n,
        g=9.81,
        walls="mirror" if mirror_walls else "particles",
    )
    info.update(meta or {})
    solids = None
    if obstacles:
        solids = np.concatenate([obstacle_particles(b, dx=dx, planes=planes, h=h)
                                 for b in obstacles])  # fmt: skip
    return assemble(
        fluid=fluid,
        density=density,
        walls=walls,
        dx=dx,
        rho0=rho0,
        c0=c0,
        dt=dt,
        physics=physics,
        box_lo=lo,
        box_hi=hi,
        v_scale=v_scale,
        planes=planes,
        no_slip=no_slip,
        ghost_region=((0.0,) * dim, (length, height, width)[:dim]),
        wall_reach=WALL_REACH * dx if mirror_walls else None,
        dtype=dtype,
        params=params,
        meta=info,
        solids=solids,
        obstacles=tuple(
            (b.lo, tuple(a + s for a, s in zip(b.lo, b.size, strict=True))) for b in obstacles
        ),  # fmt: skip
    )
