"""The three objects every function takes: static ``Config``, differentiable ``Params``,
and the particle ``State``.

* ``State`` holds fluid particles only (walls never move); every leaf is float and
  batched over particles, so ``jax.grad`` and ``jax.vmap`` see nothing else.
* ``Params`` holds every continuous constant a user may want to fit, as scalar
  arrays: these are what ``jax.grad`` differentiates.
* ``Config`` is a frozen, hashable dataclass passed as a static argument. It says
  which physics terms are on, so a term that is off is never traced or compiled, and
  it carries the geometry constants and the neighbour-list capacities.
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp

MODELS = ("sph", "xsph", "les")
#: Physics.density_diffusion's forms.
DENSITY_DIFFUSION = ("none", "molteni", "fourtakis")
#: Physics.continuity's velocities.
CONTINUITY = ("particle", "xsph")
#: Physics.obstacle's densities of the obstacles' particles.
OBSTACLE = ("extrapolated", "summation")
#: Physics.integrator: the paper's predictor-corrector, or the same two rate
#: evaluations arranged as a position-Verlet step (integrate.pc_step).
INTEGRATOR = ("pc", "verlet")


class State(NamedTuple):
    """Fluid particles. position and velocity (N, d) in m and m/s; density (N,) kg/m^3."""

    position: jax.Array
    velocity: jax.Array
    density: jax.Array


class Params(NamedTuple):
    """Differentiable model constants (scalars).

    cs: Smagorinsky constant C_S (eq. 26), dimensionless.
    eps: XSPH coefficient epsilon (eq. 25), dimensionless.
    nu: molecular kinematic viscosity, m^2/s.
    alpha: Monaghan artificial-viscosity coefficient (baseline model), dimensionless.
    delta_h: LES filter width over h (the paper's Delta = 4h), dimensionless.
    wall_k: Monaghan-Kajtar wall force constant K, m^2/s^2.
    k_visc: constant in front of nu in the Pi_ab term (eq. 21), dimensionless.
    delta: density-diffusion coefficient (delta-SPH; Physics.density_diffusion),
        dimensionless.
    """

    cs: jax.Array
    eps: jax.Array
    nu: jax.Array
    alpha: jax.Array
    delta_h: jax.Array
    wall_k: jax.Array
    k_visc: jax.Array
    delta: jax.Array

    def replace(self, **kw) -> Params:
        return self._replace(**{k: jnp.asarray(v, dtype=self.cs.dtype) for k, v in kw.items()})

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in self._asdict().items()}


@dataclasses.dataclass(frozen=True)
class Physics:
    """Which terms are compiled into the rate function.

    viscosity: 'pi' (eq. 21, K_visc nu (v.r)/(rho (r^2+eta^2))), 'morris' (the Morris /
        Lo & Shao Laplacian) or 'none'.
    visc_pairs: 'approaching' (as printed: only pairs with v_ab . r_ab < 0) or 'all';
        applies to the 'pi' form and to the artificial viscosity.
    artificial: Monaghan's artificial viscosity alpha c0 h (the `sph` baseline).
    xsph: particles move with the XSPH-smoothed velocity (eq. 25, explicit form).
    les: Smagorinsky eddy viscosity nu_t = (C_S Delta)^2 |S| added to nu (eq. 26).
    wall_friction: the viscous term also acts between fluid and (resting) wall particles.
    wall_shear: the eddy viscosity's velocity gradient (eq. 27) sees the no-slip faces
        (Config.no_slip): their mirror ghosts enter it with velocity -v, the image of
        a wall at rest, instead of the slip mirror; perfect-slip planes stay slip. On
        in the `les` model: the paper's walls are no-slip, and the wall friction already
        treats them so; off, a shear over the bed gives the bed row 0.45 of its nu_t
        (tests/test_wall_shear.py). The results in docs/ labelled `--no-wall-shear`
        ran without it.
    gravity: g = 9.81 m/s^2 downwards along axis 1 (y, in 2D and 3D).
    density_diffusion: 'none' (the paper's continuity equation), 'molteni' (Molteni &
        Colagrossi 2009: delta h c0 times the SPH Laplacian of rho) or 'fourtakis' (the
        same with the hydrostatic density difference of each pair taken out, after
        Fourtakis et al. 2019, DualSPHysics' default): see physics.density_diffusion.
        Off in the three presets; ``preset(..., stabilise=True)`` turns it on
        ('fourtakis', delta = 0.1, with STABILISERS' artificial viscosity), which
        delays still water's departure from rest in `xsph` and `les`
        (docs/stability.md).
    continuity: 'particle' (the paper: drho/dt from the particle velocity v) or
        'xsph' (from the velocity the particles move at, XSPH's v_hat, so that the
        density follows the positions; needs xsph). With 'particle' and XSPH the
        density does not see all of the motion: after a dam break the `les` water
        loses volume while its density stays at rho0 (docs/stability.md).
    obstacle: how an obstacle's particles get their density, and so their pressure
        (boundary.solid_density): 'summation' (the default: the kernel sum of the
        fluid around each one plus a constant set at the start, Config.solid_offset,
        so that it starts at Adami's value; never below rho0) or 'extrapolated' (Adami,
        Hu & Adams 2012: the pressure interpolated from the fluid around each one at
        every step, hydrostatic part included). With 'summation' the box's force is
        the gradient of an elastic energy, and still water around a box stays at rest
        for 10 s (2D, nx = 10), which it does not with 'extrapolated'
        (docs/stability.md). Only
        scenes with obstacles compile either.
    obstacle_backstop: the Monaghan-Kajtar backstop of the tank's walls (params.wall_k,
        reaching Config.wall_reach: silent at the rest stand-off) from the obstacles'
        particles too, with their spacing dx (beta = 1). Their pressure alone lets a
        fluid particle onto a face at rest, and the settled start stalls there
        (docs/stability.md). On by default: with it every box packing tried settles,
        and MARIN's dam break reads the same heights (to 0.006 m) and the same impact
        pressures on the box (docs/validation.md). Only scenes with obstacles compile
        it.
    integrator: how a time step combines its two rate evaluations (integrate.pc_step):
        'pc', the paper's predictor-corrector (Monaghan 1989), which is the explicit
        midpoint rule, or 'verlet', a position-Verlet step built from the same two
        evaluations plus the velocity-linear part of a third (the continuity and XSPH
        sums). 'pc' multiplies an undamped oscillation of frequency omega by
        sqrt(1 + (omega dt)^4 / 4) a step; at the fastest sound waves of a still tank
        (about 1.1 c0 / h) and the paper's dt that is a growth of 1.9/s at nx = 20
        (jaxsph.modes.step_growth), which float32 rounding seeds and float64 barely
        does. 'verlet' keeps such an oscillation's amplitude (docs/stability.md).
    """

    viscosity: str = "pi"
    visc_pairs: str = "approaching"
    artificial: bool = False
    xsph: bool = True
    les: bool = True
    wall_friction: bool = True
    gravity: bool = True
    wall_shear: bool = True
    density_diffusion: str = "none"
    continuity: str = "particle"
    obstacle: str = "summation"
    obstacle_backstop: bool = True
    integrator: str = "pc"

    def __post_init__(self):
        if self.viscosity not in ("pi", "morris", "none"):
            raise ValueError(f"unknown viscosity form {self.viscosity!r}")
        if self.visc_pairs not in ("approaching", "all"):
            raise ValueError(f"unknown visc_pairs {self.visc_pairs!r}")
        if self.density_diffusion not in DENSITY_DIFFUSION:
            raise ValueError(
                f"unknown density_diffusion {self.density_diffusion!r}; choose one of "
                + ", ".join(DENSITY_DIFFUSION)
            )
        if self.continuity not in CONTINUITY:
            raise ValueError(f"unknown continuity {self.continuity!r}; choose particle or xsph")
        if self.continuity == "xsph" and not self.xsph:
            raise ValueError("continuity 'xsph' uses the XSPH velocity: needs xsph")
        if self.integrator not in INTEGRATOR:
            raise ValueError(f"unknown integrator {self.integrator!r}; choose pc or verlet")
        if self.obstacle not in OBSTACLE:
            raise ValueError(
                f"unknown obstacle {self.obstacle!r}; choose extrapolated or summation"
            )


#: What ``preset(model, stabilise=True)`` adds to the paper's `xsph` and `les`
#: equations: a small artificial viscosity (alpha = MODEL_PARAMS) and Fourtakis'
#: density diffusion. Without them the lattice of a tank at rest rearranges into
#: particle-scale motion of 3-5 % of sqrt(g H0) within 1-2 s; with them it leaves rest
#: later (3-9 s in 2D at nx = 10 and 20) but still does, and the dam-break front and
#: the fitted C_S change (docs/stability.md). Off by default: a settled start
#: (jaxsph.packing) removes the cause instead, without changing the equations.
STABILISERS = {"artificial": True, "density_diffusion": "fourtakis"}
#: [decision] The time step and continuity equation of the `xsph` and `les` presets, not
#: the paper's (`pc` and `particle`, one option away: ``preset(model, **PAPER_SCHEME)``,
#: ``--integrator pc --continuity particle``). With the paper's, a settled still tank
#: leaves rest in float64 at nx = 40 and on the 3D slab and in `mixed` at nx = 20 (the
#: predictor-corrector amplifies the fastest sound waves; the continuity equation that
#: ignores XSPH's velocity leaves slow growing modes), a dam break's water shrinks by
#: 20 % in 10 s while its energy rises, and eps = 1 and C_S = 0 at Martin & Moyce's scale
#: stop at the impact. With these, the settled 2D tanks in float64 and `mixed` and the
#: slab's in float64 stay at rest for 10 s, the `les` dam break holds 10 s in 2D and on
#: the slab, and both settings run to 1 s (docs/stability.md); the fitted C_S at nx = 10
#: moves by 0.08-0.5 sigma, toward smaller C_S (docs/calibration.md).
XSPH_SCHEME = {"integrator": "verlet", "continuity": "xsph"}
#: The paper's step and continuity equation (Monaghan's predictor-corrector, and the
#: density following each particle's own velocity).
PAPER_SCHEME = {"integrator": "pc", "continuity": "particle"}
#: The Params defaults that depend on the model: the artificial-viscosity coefficient of
#: Monaghan's `sph` baseline, and the smaller one that stabilises `xsph` and `les`
#: (used only where the artificial viscosity is on).
MODEL_PARAMS = {"sph": {"alpha": 0.1}, "xsph": {"alpha": 0.05}, "les": {"alpha": 0.05}}


def preset(model: str, *, stabilise: bool = False, **overrides) -> Physics:
    """The paper's three models: 'sph' (Monaghan's original, Fig. 4, with the paper's
    step), 'xsph' and 'les' (the paper's proposal, Fig. 5, with XSPH_SCHEME's step and
    continuity; ``**PAPER_SCHEME`` gives the paper's), the last two with the STABILISERS
    if ``stabilise``. Keyword overrides switch single terms."""
    if model == "sph":
        base = Physics(viscosity="none", artificial=True, xsph=False, les=False, wall_shear=False)
    elif model == "xsph":
        base = Physics(viscosity="pi", artificial=False, xsph=True, les=False, wall_shear=False,
                       **XSPH_SCHEME)  # fmt: skip
    elif model == "les":
        base = Physics(viscosity="pi", artificial=False, xsph=True, les=True, **XSPH_SCHEME)
    else:
        raise ValueError(f"unknown model {model!r}; choose one of {', '.join(MODELS)}")
    if model != "sph" and stabilise:
        base = dataclasses.replace(base, **STABILISERS)
    return dataclasses.replace(base, **overrides)


@dataclasses.dataclass(frozen=True)
class Grid:
    """Static cell-list geometry: origin lo (m), cell side (m), cells per axis, and the
    reach: the cells on each side of a query's own that hold its neighbours (the cell
    side is at least r_cut / reach)."""

    lo: tuple[float, ...]
    cell: float
    shape: tuple[int, ...]
    reach: int = 1

    @property
    def n_cells(self) -> int:
        n = 1
        for s in self.shape:
            n *= s
        return n


def image_sets(planes) -> tuple[tuple[tuple[int, float, int], ...], ...]:
    """Every non-empty set of planes with at most one plane per axis: each plane's
    image, and the corner images of two (or three) planes on different axes."""
    by_axis: dict[int, list] = {}
    for plane in planes:
        by_axis.setdefault(plane[0], []).append(tuple(plane))
    combos = itertools.product(*([None, *ps] for ps in by_axis.values()))
    return tuple(img for c in combos if (img := tuple(p for p in c if p is not None)))


@dataclasses.dataclass(frozen=True)
class Config:
    """Static description of a simulation; hashable, so it is a jit static argument.

    dim: 2 or 3. dx: initial particle spacing (m); h: smoothing length (m).
    mass: fluid particle mass (kg); rho0 (kg/m^3), c0 (m/s), gamma: Tait EOS (eq. 22-23).
    dt: time step (s). n_fluid, n_wall: particle counts. wall_beta: boundary spacing is
    dx / wall_beta. wall_reach: range of the wall repulsion (m; None: 2h).
    planes: mirror planes (axis, position, side), side +1 where the fluid lies on the
    positive side; their images (boundary.py) supply the fluid missing beyond the plane.
    ghost_caps: the number of ghost slots per image (``images``).
    grid, cell_cap, k_cap, skin, rebuild_every: the neighbour list (see neighbors.py).
    wall_cell_cap, wall_rows, kw_cap: the wall table (neighbors.build_wall_table):
    wall particles per cell, rows that may have wall partners (per shard), and wall
    partners per row.
    shards: number of devices the fluid rows are split over (1: no sharding).
    n_solid, ks_cap: the obstacles' wall particles (boundary.py), stored after the
    Monaghan-Kajtar ones in the walls array, and the fluid partners per solid particle
    in the table from which their density follows.
    """

    dim: int
    dx: float
    h: float
    mass: float
    rho0: float
    c0: float
    dt: float
    n_fluid: int
    n_wall: int
    grid: Grid
    cell_cap: int
    k_cap: int
    skin: float
    rebuild_every: int
    physics: Physics = Physics()
    gamma: float = 7.0
    g: float = 9.81
    wall_beta: float = 2.0
    wall_reach: float | None = None
    planes: tuple[tuple[int, float, int], ...] = ()
    #: the planes that are no-slip walls (the tank faces), for Physics.wall_shear
    no_slip: tuple[tuple[int, float, int], ...] = ()
    ghost_caps: tuple[int, ...] = ()
    wall_cell_cap: int = 0
    wall_rows: int = 0
    kw_cap: int = 0
    shards: int = 1
    n_solid: int = 0
    ks_cap: int = 0
    #: the obstacles as boxes ((lo...), (hi...)) in m, for boundary.reflect_into_fluid_side
    obstacles: tuple = ()
    #: Physics.obstacle 'summation': c_s (kg/m^3) of each obstacle particle, its
    #: density being max(rho0, c_s + m sum_f W_sf) (boundary.summation_offsets)
    solid_offset: tuple[float, ...] = ()

    def __post_init__(self):
        if len(self.ghost_caps) != len(self.images):
            raise ValueError(f"{len(self.images)} images but {len(self.ghost_caps)} ghost caps")

    @property
    def images(self) -> tuple[tuple[tuple[int, float, int], ...], ...]:
        return image_sets(self.planes)

    @property
    def n_ghost(self) -> int:
        return sum(self.ghost_caps)

    @property
    def n_points(self) -> int:
        return self.n_fluid + self.n_wall + self.n_ghost + self.n_solid

    @property
    def solid_start(self) -> int:
        """Where the obstacles' particles begin in the point array (after the ghosts)."""
        return self.n_fluid + self.n_wall + self.n_ghost

    @property
    def r_list(self) -> float:
        return 2.0 * self.h + self.skin

    @property
    def B(self) -> float:
        """Tait stiffness B = rho0 c0^2 / gamma (Pa)."""
        return self.rho0 * self.c0**2 / self.gamma

    def replace(self, **kw) -> Config:
        return dataclasses.replace(self, **kw)


def make_params(
    *,
    cs: float = 0.13,
    eps: float = 0.5,
    nu: float = 1.0e-6,
    alpha: float = 0.1,
    delta_h: float = 4.0,
    wall_k: float,
    k_visc: float,
    delta: float = 0.1,
    dtype=jnp.float32,
) -> Params:
    """Params with the paper's defaults; every leaf is a scalar array of ``dtype``."""
    vals = dict(
        cs=cs,
        eps=eps,
        nu=nu,
        alpha=alpha,
        delta_h=delta_h,
        wall_k=wall_k,
        k_visc=k_visc,
        delta=delta,
    )
    return Params(**{k: jnp.asarray(v, dtype=dtype) for k, v in vals.items()})
