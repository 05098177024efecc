"""What every scene builds: (config, params, state, walls) plus host-side metadata."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxsph import boundary
from jaxsph.integrate import stable_dt
from jaxsph.neighbors import make_grid, suggest_capacity, suggest_wall_capacity
from jaxsph.state import Config, Params, Physics, State, image_sets, make_params

H_OVER_DX = 1.3  # [decision] PHYSICS.md: the paper does not give h / dx
SKIN_OVER_H = 0.5
#: Cells of side r_list / reach, by dimension (neighbors.make_grid). In 2D, reach 2
#: scans 5 runs of 5 half-cells (2D nx = 40 at t = 0.1 s: 120 candidates a row, build
#: 5.1 ms) instead of 3 runs of 3 cells (150, 6.6 ms); in the 3D slab the two tie
#: (1575 against 1746 candidates, 75 against 79 ms a build) and reach 2's smaller
#: runs outgrew their first capacity, so 3D keeps reach 1.
CELL_REACH = {2: 2, 3: 1}
# [decision] Monaghan-Kajtar K = 1.5 g H0 = 0.0075 c0^2 (PHYSICS.md: of order g H0;
# c0^2 = 200 g H0). The tank scenes set their own (dam_break.py).
WALL_K_OVER_C2 = 0.0075
#: [decision] The default dt is the paper's 1e-4 s or this fraction of the limit at rest
#: (integrate.stable_dt), whichever is smaller. The paper's dt is 0.84 of that limit on
#: its own case (nx = 20), and its flow breaks the acoustic limit near the far-wall
#: impact in `les` (1.24 of it in 2D, float32, to 0.3 s; 1.06-1.07 in the 3D slab:
#: docs/physics.md); finer cases keep its margin (2D nx = 40: dt 5.06e-5 s, at most 1.08 at
#: the impact). The earlier 0.999 broke the limit from the first steps at nx = 40
#: (dt / limit up to 1.31 by t = 0.6 s, `les` and `sph`).
DT_FRACTION = 0.85


@dataclasses.dataclass(frozen=True)
class Scene:
    """A ready-to-run case.

    config: static Config; params: Params; state: initial State; walls: (Nw, d) array.
    meta: host-side facts for output (name, L, H0, tank size, ...), plain Python values.
    gauges: what a run records besides the front and the frames (jaxsph.gauges).
    """

    config: Config
    params: Params
    state: State
    walls: jax.Array
    meta: dict
    gauges: tuple = ()

    def with_params(self, **kw) -> Scene:
        return dataclasses.replace(self, params=self.params.replace(**kw))

    def with_gauges(self, *gauges) -> Scene:
        """The scene recording these gauges (jaxsph.gauges.Pressure, Height, Front)
        instead of its own; ValueError names a gauge that does not fit the scene."""
        from jaxsph.gauges import check

        return dataclasses.replace(self, gauges=check(gauges, self))

    @property
    def dtype(self):
        return self.state.position.dtype


def shard(scene: Scene, n: int | None = None) -> Scene:
    """The scene with its fluid rows split over ``n`` devices (default: all local ones).

    The rollout then runs under shard_map and all-gathers the state before every rate
    evaluation. Results equal the unsharded run to round-off. On this project's 2-core
    CPU (two host devices from XLA_FLAGS=--xla_force_host_platform_device_count=2) it
    was measured slower than one device (0.10 against 0.31 M particle-steps/s, 2D,
    800 particles): it is meant for machines with several accelerators.
    """
    n = jax.local_device_count() if n is None else int(n)
    if n < 1 or n > jax.local_device_count():
        raise ValueError(f"cannot shard over {n} devices; {jax.local_device_count()} available")
    if scene.config.n_fluid % n:
        raise ValueError(f"{scene.config.n_fluid} fluid particles do not split over {n} devices")
    return dataclasses.replace(scene, config=scene.config.replace(shards=n))


#: float32, float64, or mixed: float32 arithmetic over positions and densities held in
#: float64 (with_arithmetic).
PRECISIONS = ("float32", "float64", "mixed")


def check_dtype(precision: str):
    """The jnp dtype a scene of ``precision`` (PRECISIONS) is built in: float32 for
    'float32', float64 for 'float64' and for 'mixed', whose arithmetic is narrowed to
    float32 once it is built (with_arithmetic). float64 and mixed need jax_enable_x64."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be float32, float64 or mixed, not {precision!r}")
    if precision != "float32" and not jax.config.jax_enable_x64:
        raise ValueError(
            f"{precision} needs 64-bit JAX: call jax.config.update('jax_enable_x64', True) first"
        )
    return jnp.float32 if precision == "float32" else jnp.float64


def enable_precision(precision: str) -> None:
    """Turn on 64-bit JAX where ``precision`` needs it (float64 and mixed): for a command
    line, before it builds anything; a library leaves that to its user (check_dtype)."""
    if precision != "float32":
        jax.config.update("jax_enable_x64", True)


def with_arithmetic(scene: Scene, precision: str) -> Scene:
    """The built scene with the arithmetic of ``precision``. For 'mixed' (a scene built,
    and settled, in float64) the velocity, the walls and the parameters, and so every
    pair sum, become float32 while the positions and densities stay float64
    (integrate.pc_step evaluates the rates in the velocity's precision): a float32 step
    adds dt v, about 1e-9 m in still water, to positions whose last digit is 3e-8 m, and
    the float64 state keeps what float32 would round away (docs/stability.md). Other
    precisions: the scene unchanged."""
    if precision != "mixed":
        return scene
    f32 = jnp.float32
    s = scene.state
    return dataclasses.replace(
        scene,
        state=State(s.position, jnp.asarray(s.velocity, f32), s.density),
        params=Params(*(jnp.asarray(v, f32) for v in scene.params)),
        walls=jnp.asarray(scene.walls, f32),
        meta=dict(scene.meta, precision="mixed"),
    )


def lattice(counts, dx: float, *, origin=None) -> np.ndarray:
    """Cell-centred lattice points ((i + 1/2) dx, ...) for the given counts per axis."""
    axes = [(np.arange(n) + 0.5) * dx for n in counts]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(counts))
    return pts if origin is None else pts + np.asarray(origin)


def hydrostatic_density(y, *, depth: float, rho0: float, c0: float, gamma: float = 7.0, g=9.81):
    """Density that balances gravity under the Tait EOS: p = rho0 g (depth - y)."""
    B = rho0 * c0**2 / gamma
    return rho0 * (1.0 + rho0 * g * np.maximum(depth - y, 0.0) / B) ** (1.0 / gamma)


def assemble(
    *,
    fluid: np.ndarray,
    velocity: np.ndarray | None = None,
    density: np.ndarray,
    walls: np.ndarray,
    dx: float,
    rho0: float,
    c0: float,
    dt: float | None,
    physics: Physics,
    box_lo,
    box_hi,
    v_scale: float,
    planes=(),
    no_slip=(),
    ghost_region=None,
    wall_reach=None,
    dtype=jnp.float32,
    params: dict | None = None,
    meta: dict | None = None,
    capacity_margin: float = 1.2,
    solids: np.ndarray | None = None,
    obstacles=(),
) -> Scene:
    """Build the Config (grid, capacities, rebuild interval) and the pytrees of a scene.

    box_lo, box_hi: the region the cell grid covers (points outside are clipped into
    edge cells, which stays correct). v_scale: the speed (m/s) used to choose how many
    steps a neighbour table is reused; a run that moves faster is caught by the skin
    check and re-run with a shorter interval. planes: mirror planes (Config.planes);
    no_slip: those of them that are no-slip walls (Config.no_slip).
    ghost_region: (lo, hi) of the box the fluid can reach, which bounds how many
    particles can be near a plane and so sizes each image's ghost slots (without it,
    every image gets a slot per fluid particle). wall_reach: Config.wall_reach.
    solids: (Ns, d) the obstacles' particles (boundary.py), stored after the walls;
    obstacles: their boxes (Config.obstacles).
    """
    dim = fluid.shape[1]
    h = H_OVER_DX * dx
    skin = SKIN_OVER_H * h
    n_wall = walls.shape[0]
    # [decision] K_visc = 2 (d + 2), the continuum value (Monaghan 2005).
    k_visc = 2.0 * (dim + 2)
    defaults = dict(wall_k=WALL_K_OVER_C2 * c0**2, k_visc=k_visc)
    defaults.update(params or {})
    prm: Params = make_params(dtype=dtype, **defaults)
    grid = make_grid(box_lo, box_hi, 2.0 * h + skin, reach=CELL_REACH[dim])
    proto = Config(
        dim=dim,
        dx=dx,
        h=h,
        mass=rho0 * dx**dim,
        rho0=rho0,
        c0=c0,
        dt=1.0,
        n_fluid=fluid.shape[0],
        n_wall=n_wall,
        grid=grid,
        cell_cap=1,
        k_cap=1,
        skin=skin,
        rebuild_every=1,
        physics=physics,
        planes=tuple(planes),
        no_slip=tuple(no_slip),
        wall_reach=wall_reach,
        ghost_caps=(fluid.shape[0],) * len(image_sets(planes)),
        n_solid=0 if solids is None else len(solids),
        obstacles=tuple(obstacles),
    )
    proto = proto.replace(ghost_caps=_ghost_caps(proto, fluid, ghost_region))
    if dt is None:
        dt = min(1.0e-4, DT_FRACTION * min(stable_dt(proto, prm)))
    vel = np.zeros_like(fluid) if velocity is None else velocity
    state = State(
        position=jnp.asarray(fluid, dtype),
        velocity=jnp.asarray(vel, dtype),
        density=jnp.asarray(density, dtype),
    )
    walls_j = jnp.asarray(walls.reshape(-1, dim), dtype)
    if proto.n_solid:
        walls_j = jnp.concatenate([walls_j, jnp.asarray(solids, dtype)])
        # Every lattice site within the list cutoff may hold fluid: an obstacle's
        # particle can have that many partners (plus a margin) once water reaches it.
        ball = (math.pi if dim == 2 else 4.0 * math.pi / 3.0) * (proto.r_list / dx) ** dim
        wall_caps = dict(ks_cap=int(math.ceil(1.3 * ball)) + 2)
    else:
        wall_caps = {}
    points, active, _, _ = boundary.table_points(proto, state, walls_j)
    points = np.asarray(points)
    cell_cap, k_cap = suggest_capacity(
        points if active is None else points[np.asarray(active)],
        fluid.shape[0],
        grid=grid,
        r_cut=proto.r_list,
        margin=capacity_margin,
    )
    if n_wall:
        wc, rows, kw = suggest_wall_capacity(fluid, walls.reshape(-1, dim), grid=grid,
                                             r_cut=proto.r_list)  # fmt: skip
        wall_caps.update(wall_cell_cap=wc, wall_rows=rows, kw_cap=kw)
    rebuild = max(1, min(50, int(0.5 * skin / (max(v_scale, 1e-12) * dt))))
    config = proto.replace(
        dt=float(dt),
        cell_cap=cell_cap,
        k_cap=k_cap,
        rebuild_every=rebuild,
        **wall_caps,
    )
    if config.n_solid and physics.obstacle == "summation":
        config = config.replace(solid_offset=boundary.summation_offsets(config, state, walls_j))
    return Scene(config=config, params=prm, state=state, walls=walls_j, meta=dict(meta or {}))


def _ghost_caps(config: Config, fluid: np.ndarray, region) -> tuple[int, ...]:
    """Ghost slots per image: how many particles at spacing dx fit in the part of
    ``region`` within the list cutoff of the image's planes (20 % margin), and never
    fewer than 1.5 times the number near them now; at most one per fluid particle."""
    n = fluid.shape[0]
    x = jnp.asarray(fluid)
    caps = []
    for image in config.images:
        now = int(jnp.sum(boundary.near_image(x, image, config.r_list)))
        if region is None:
            caps.append(n)
            continue
        lo, hi = region
        fit = 1.2
        axes = {axis for axis, _, _ in image}
        for a in range(config.dim):
            span = config.r_list + config.dx if a in axes else hi[a] - lo[a]
            fit *= math.ceil(span / config.dx)
        caps.append(int(min(n, max(fit, 1.5 * now + 8))))
    return tuple(caps)


def speed_of_sound(depth: float, g: float = 9.81) -> float:
    """c0 = 10 sqrt(2 g H0), i.e. B = 200 rho0 g H0 / gamma (eqs. 22-23)."""
    return 10.0 * math.sqrt(2.0 * g * depth)
