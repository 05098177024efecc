"""The Koshizuka water-column collapse (paper section 5) and a tank of still water:
the paper's tank (scenes.tank) with one block of water."""

from __future__ import annotations

from jaxsph.packing import DEFAULT_DENSITIES
from jaxsph.scenes.base import Scene, with_arithmetic
from jaxsph.scenes.tank import Block, BoxError, lattice_block, tank_scene

KOSHIZUKA_L = 0.146  # m, column width of Koshizuka, Tamako & Oka (1995)
SLAB_LAYERS = 4  # particles across the paper's 3D slab


def _tank_factory(name: str, *, size, length, doc: str):
    """A public scene builder: a block of ``size(L)`` (x, y) in a tank ``length(L)`` long
    with 4L-high walls."""

    def build(
        *,
        dim: int = 2,
        model: str = "les",
        nx: int = 20,
        column_width: float = KOSHIZUKA_L,
        dt: float | None = None,
        precision: str = "float32",
        layers: int = SLAB_LAYERS,
        physics_overrides: dict | None = None,
        params: dict | None = None,
        mirror_walls: bool = True,
        stabilise: bool = False,
        settle: bool = False,
        settle_seed: int = 0,
        settle_log=None,
        settle_from: str | None = None,
        settle_relaxed: str | None = None,
        settle_densities: str = DEFAULT_DENSITIES,
        obstacles=(),
    ) -> Scene:
        if dim not in (2, 3):
            raise ValueError(f"dim must be 2 or 3, not {dim}")
        if nx < 2:
            raise ValueError(f"nx must be at least 2, not {nx}")
        if not column_width > 0:
            raise ValueError(f"column width must be positive, not {column_width}")
        L = float(column_width)
        dx = L / nx
        width = layers * dx if dim == 3 else 0.0
        block = Block(lo=(0.0,) * dim, size=size(L) + ((width,) if dim == 3 else ()))
        tank = (length(L), 4.0 * L, width)[:dim]
        solids = tuple(_obstacle(b, L=L, dx=dx, tank=tank) for b in obstacles)
        scene = tank_scene(
            scene=name, dim=dim, model=model, dx=dx, length=length(L), height=4.0 * L,
            width=width, blocks=[block], length_scale=L, dt=dt, precision=precision,
            physics_overrides=physics_overrides, params=params, stabilise=stabilise,
            mirror_walls=mirror_walls, meta=dict(nx=nx), obstacles=solids,
        )  # fmt: skip
        if settle:
            from jaxsph.packing import settle as settle_scene

            scene, _ = settle_scene(scene, seed=settle_seed, log=settle_log, reuse=settle_from,
                                    relaxed=settle_relaxed, densities=settle_densities)  # fmt: skip
        return with_arithmetic(scene, precision)  # a mixed scene settles in float64

    build.__name__ = build.__qualname__ = name.replace("-", "_")
    build.__doc__ = doc + _ARGS
    return build


def _obstacle(box, *, L: float, dx: float, tank) -> Block:
    """A (lower corner, size) pair in units of L as a Block in m; in 3D a 2D pair spans
    the slab's width. ValueError unless it lies inside the tank (its extent ``tank``,
    m) and each size is a whole number of dx (tank.lattice_block)."""
    dim = len(tank)
    lo, size = (tuple(float(v) * L for v in part) for part in box)
    if dim == 3 and len(lo) == 2:
        lo, size = lo + (0.0,), size + (tank[2],)
    if len(lo) != dim or len(size) != dim:
        raise ValueError(f"an obstacle needs a corner and a size of {dim} numbers, not {box}")
    try:
        return lattice_block(lo, size, dx=dx, extent=tank)
    except BoxError as e:
        raise ValueError(f"the obstacle {box} (in L){' size' if e.field else ''}: {e}") from None


_ARGS = """

    dim: 2, or 3 for a slab ``layers`` particles thick between perfect-slip planes.
    model: 'sph', 'xsph' or 'les' (state.preset); physics_overrides switch single terms;
    stabilise: xsph and les with the state.STABILISERS (not the paper's equations).
    settle (still water only): start from the equilibrium that jaxsph.packing.settle
    finds from the lattice jittered with seed ``settle_seed``, which stays at rest for
    10 s in float64 (in float32 only in `sph`); the square lattice itself is unstable
    under the load (docs/stability.md). settle_log: a callable for the relaxation's
    progress lines (one every 5,000 iterations; the 3D slab's takes many minutes).
    settle_from: the file of an interrupted run of this scene, whose settled start is
    read instead of relaxed again (packing.settle's ``reuse``). settle_relaxed: the file
    of a float64 or mixed run of this tank, settled with the same seed, whose start
    takes the place of the float64 relaxation (packing.settle's ``relaxed``).
    settle_densities: 'hydrostatic' (the default) or 'continuity', packing.settle's
    ``densities``: with 'hydrostatic' the settled water holds the hydrostatic pressure,
    with 'continuity' the pressure its packing gives (within 1 % of rho0 g H0 at the
    bed for 4 of 8 seeds at nx = 10).
    nx: particles across L (dx = L / nx). column_width: L in m. dt: s (default: 1e-4 or
    the stability limit). precision: 'float32', 'float64' or 'mixed' (float32
    arithmetic over float64 positions and densities: base.with_arithmetic).
    params: Params overrides.
    obstacles: solid boxes (docs/scenes.md#obstacles), each a (lower corner, size) pair
    in units of L, each size a whole number of dx; the water is cut out of them.
    """

dam_break = _tank_factory(
    "dam-break",
    size=lambda L: (L, 2.0 * L),
    length=lambda L: 4.0 * L,
    doc="""Water column L wide and 2L high at the left end of a tank 4L long, at rest.

    2 nx particles up; walls 4L high (open top). Densities start hydrostatic so the
    column does not ring at t = 0.""",
)

hydrostatic = _tank_factory(
    "hydrostatic",
    size=lambda L: (2.0 * L, L),
    length=lambda L: 2.0 * L,
    doc="""Still water: a tank 2L long filled to depth H0 = L (2 nx by nx particles).""",
)
