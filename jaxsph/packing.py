"""A stable start for water at rest: the particles settled into an equilibrium.

A square lattice under its own weight is a saddle of the discrete equations, not a
minimum: ``jaxsph.modes.linear_modes`` finds static unstable modes on the bed that grow
at 11/s (2D nx = 10) to 24/s (nx = 20), so a still tank started on the lattice leaves
rest within seconds in every model (docs/stability.md). ``settle`` moves the particles
to a nearby stable equilibrium before the run: it jitters the lattice (so that the
descent leaves the saddle) and minimises the energy with FIRE, the fast inertial
relaxation of Bitzek et al. (2006, Phys. Rev. Lett. 97, 170201), driven by the
scene's own forces at rest.

At rest only the conservative terms act: the pressure gradient (eq. 20), gravity and
the wall forces. The viscous terms, the eddy viscosity, XSPH and density diffusion
vanish or do not move particles, so the relaxation compiles none of them, and one
settled packing serves every model. With ``densities='continuity'`` the densities
follow the particles by the continuity equation (eq. 18) integrated along the
relaxation path. With them the pressure force is the gradient of the potential plus
elastic (Tait) energy, so the relaxation descends that energy and stops where its
gradient vanishes. That is a
minimum, where the linearised equations have no static unstable mode, or a saddle;
the saddle probe (SADDLE_KICK) kicks the result and relaxes again until the particles
fall back. The result is an equilibrium of the discrete equations to ``tol``: the
particles start at rest with the densities they settled to, and nothing seeds a
departure. In float64 every model then stays at rest for 10 s (2D, nx = 10 and 20);
in float32 the models with XSPH still leave rest. Precision 'mixed' (float32
arithmetic over a float64 state, settled in float64) holds them at nx = 10, and at
nx = 20 with the Verlet step (docs/stability.md).

The densities that follow by continuity leave each packing the pressure that its
arrangement gives: across 8 seeds at nx = 10 the bed pressure scatters by 2.4 %.
``densities='hydrostatic'``, the default, holds them instead at the density of water
at rest at each particle's height (compressible_hydrostatic_density), so the
positions go where the discrete equations carry the hydrostatic pressure: every
packing of 8 seeds at nx = 10, 20 and 40 reads 0.9996 rho0 g H0 at the bed. The
saddle probes relax by continuity, and a packing they move off a saddle relaxes
again under the hydrostatic densities.

The relaxation runs in float64 from the scene's start and constants, and the packing
is cast to the scene's precision. Packings are cached within a process by everything
that decides them (the force config and wall constant, the start, the jitter, seed,
tol, the probe and the densities), so the models of one tank share one relaxation.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxsph import boundary
from jaxsph.integrate import neighbor_table
from jaxsph.physics import rates
from jaxsph.state import Config, Params, State

# FIRE's constants (Bitzek et al. 2006, their recommended values): steps of descent
# before the step may grow, its growth and cut factors, the start of the mixing
# parameter alpha and its decay.
FIRE_N_MIN = 5
FIRE_GROW = 1.1
FIRE_CUT = 0.5
FIRE_ALPHA = 0.1
FIRE_ALPHA_DECAY = 0.99
#: [decision] The relaxation's largest step, over the scene's dt. The semi-implicit
#: Euler step of the fastest acoustic mode is stable up to about 1.5 times the run's
#: dt (0.85 of the acoustic limit); FIRE cuts its step whenever the power turns
#: negative, so 4 is faster (2D nx = 6: 65,000 iterations against 160,000 at 2) and
#: still converges.
DT_MAX_OVER_DT = 4.0
#: Iterations per neighbour table.
CHUNK = 50
#: Default residual (m/s^2): the largest |dv/dt| left at rest.
TOL = 1e-6
MAX_ITER = 400_000
#: settle's default jitter (dx): the one every scene's settled start takes.
JITTER = 0.1
#: [decision] The largest |dv/dt| at the start, over g, of water that ``settle`` takes:
#: the still tank's lattice starts at 0.06 g; a column with a free side (a dam break)
#: starts far above g and would collapse rather than settle.
MAX_START_RESIDUAL = 0.2

#: [decision] A float32 scene continues the relaxation in float32, so that it starts
#: from an equilibrium of the equations as float32 evaluates them, not from the
#: float64 one rounded: at most POLISH_ITER iterations, stopping once the largest
#: |dv/dt| has not fallen for POLISH_STALL chunks; the best state is kept. Without it
#: the float32 `xsph` tank of nx = 10 started from seed 1's rounded float64 packing
#: reached 0.14 sqrt(g H0) within 10 s; continued in float32 it stayed below 0.004.
#: A mixed scene is settled as a float64 one (scenes.base.with_arithmetic) and keeps
#: the float64 packing unrounded.
POLISH_ITER = 50_000
POLISH_STALL = 20

#: [decision] The saddle probe. FIRE stops where the residual is below tol, and that can
#: be a saddle as well as a minimum: without jitter the descent from the 2D nx = 6
#: lattice stops at once on its symmetric equilibrium, where a static mode grows at
#: 6.5/s. After the descent the packing is kicked by a seeded uniform displacement of
#: up to +-SADDLE_KICK dx in each component (the densities moved with it by the
#: continuity equation) and relaxed again. From a saddle the particles slide away:
#: 0.55 dx from that equilibrium, 40 times the kick's largest displacement. From a
#: minimum they fall back: 0.1-0.4 of the kick at 2D nx = 6 and 10, 1.5 once at nx = 20.
#: Beyond SADDLE_RATIO times the kick the relaxed state replaces the packing and is
#: probed again, at most MAX_ESCAPES times; otherwise the packing is kept as it was, so
#: a probe that finds a minimum changes nothing. The kick must be large enough that the
#: unstable direction's force exceeds tol. The probe sees only the energy that FIRE
#: descends: a static mode of the XSPH models' dynamics at a minimum of that energy
#: (docs/stability.md) is not a saddle, and no probe can find it.
SADDLE_KICK = 0.01
SADDLE_RATIO = 4.0
MAX_ESCAPES = 5
#: Offset of the probes' seeds from the jitter's seed.
SADDLE_SEED = 1000
#: settle's ``densities``: how the densities move while the positions descend, and
#: the default, which holds the hydrostatic pressure at every seed (docs/stability.md).
DENSITIES = ("continuity", "hydrostatic")
DEFAULT_DENSITIES = "hydrostatic"
#: How a start recorded without its densities (a run file's settled_*, a matrix row's
#: scene) is read: as settled by continuity.
UNRECORDED_DENSITIES = "continuity"

_CACHE: dict = {}


class SettleError(RuntimeError):
    """The relaxation did not settle: it left a residual above tol after max_iter
    iterations, or its neighbour table overflowed."""


class Settled(NamedTuple):
    """What ``settle`` did: iterations (the saddle probes' included), the largest |dv/dt|
    left at rest (m/s^2), the jitter (in dx) and seed, how far the particles' mean
    height fell (in dx), how many saddles the probes found and left (-1: not probed),
    and how the densities moved in the descent (settle's ``densities``)."""

    iterations: int
    residual: float
    jitter: float
    seed: int
    mean_drop_dx: float
    escapes: int = -1
    densities: str = UNRECORDED_DENSITIES


def force_config(config: Config) -> Config:
    """The config with only the forces that act at rest compiled: pressure, gravity and
    the wall forces. The obstacles take the extrapolated density: under
    Physics.obstacle 'summation' a settled scene's offsets are set from it after."""
    ph = dataclasses.replace(config.physics, viscosity="none", visc_pairs="approaching",
                             artificial=False,
                             xsph=False, les=False, wall_friction=False, wall_shear=False,
                             density_diffusion="none", continuity="particle",
                             obstacle="extrapolated")  # fmt: skip
    return config.replace(physics=ph, solid_offset=())


def _fire_chunk(config: Config, params, walls, carry, *, dt_max, depth=None):
    """CHUNK FIRE iterations with one neighbour table. carry: (x, v, rho, dt, alpha,
    n_positive). depth: None, where the densities follow the particles by continuity,
    or the depth of each particle's column (m, column_depths), which sets its density
    to the hydrostatic one at its height (compressible_hydrostatic_density). Returns the
    new carry, the largest |dv/dt| at its end, the largest displacement over the chunk
    and the table's flags."""
    x0, _, rho0 = carry[:3]
    table = neighbor_table(config, State(x0, jnp.zeros_like(x0), rho0), walls)

    def acc_and_drho(x, v, rho):
        r = rates(config, params, State(x, v, rho), walls, table)
        return r.velocity, r.density

    def body(c, _):
        x, v, rho, dt, alpha, n_pos = c
        # The force config has no velocity-dependent force: dv/dt does not see v.
        a, _ = acc_and_drho(x, jnp.zeros_like(v), rho)
        power = jnp.sum(a * v)
        v_norm, a_norm = jnp.linalg.norm(v), jnp.linalg.norm(a)
        downhill = power > 0
        grow = downhill & (n_pos > FIRE_N_MIN)
        v = jnp.where(downhill, (1 - alpha) * v + alpha * v_norm * a / (a_norm + 1e-300), 0.0)
        dt = jnp.where(downhill, jnp.where(grow, jnp.minimum(dt * FIRE_GROW, dt_max), dt),
                       dt * FIRE_CUT)  # fmt: skip
        alpha = jnp.where(downhill, jnp.where(grow, alpha * FIRE_ALPHA_DECAY, alpha),
                          FIRE_ALPHA)  # fmt: skip
        n_pos = jnp.where(downhill, n_pos + 1, 0)
        v = v + dt * a
        if depth is not None:
            s = boundary.reflect_into_fluid_side(config, State(x + dt * v, v, rho))
            rho = compressible_hydrostatic_density(config, s.position[:, 1], depth)
            return (s.position, s.velocity, rho, dt, alpha, n_pos), None
        # Continuity with the velocity the particles move at keeps rho consistent with
        # the positions, so the force stays the gradient of one energy.
        _, drho = acc_and_drho(x, v, rho)
        s = boundary.reflect_into_fluid_side(config, State(x + dt * v, v, rho + dt * drho))
        return (s.position, s.velocity, s.density, dt, alpha, n_pos), None

    carry, _ = jax.lax.scan(body, carry, None, length=CHUNK)
    x, _, rho = carry[:3]
    moved = jnp.max(jnp.linalg.norm(x - x0, axis=1))
    return carry, _rest_residual(config, params, walls, x, rho, table), moved, table.flags


def compressible_hydrostatic_density(config: Config, y, depth):
    """The density at height y (m, the bed at 0) of water at rest in a column that holds
    ``depth`` m of water at rho0 (its mass per bed area over rho0): the solution of
    dp/dy = -rho g under the Tait equation (eq. 22) whose bed pressure is the weight,
    rho0 g depth. With r = rho / rho0 it is r^(gamma-1) = r_bed^(gamma-1) -
    (gamma-1) rho0 g y / (gamma B), where r_bed^gamma = 1 + rho0 g depth / B, and rho0
    above the surface, which lies below ``depth`` by the water's compression (at the
    scenes' c0, 0.25 % of it). The scenes' lattice starts from the linear pressure
    rho0 g (depth - y) instead, whose weight the lattice's spacing does not match."""
    gm1 = config.gamma - 1.0
    bed = (1.0 + config.rho0 * config.g * depth / config.B) ** (gm1 / config.gamma)
    r = jnp.maximum(bed - gm1 * config.rho0 * config.g * y / (config.gamma * config.B), 1.0)
    return config.rho0 * r ** (1.0 / gm1)


def column_depths(config: Config, x, rho) -> np.ndarray:
    """The depth (m) of water at rho0 in the column of each particle, y + p / (rho0 g):
    the scenes start at the pressure rho0 g (depth - y) (scenes.base.hydrostatic_density),
    so at the start this is the top of the particle's water, whose weight the bed
    carries (the particles' mass is rho0 dx^dim). From a start at other densities (a
    scene settled already) each particle would get a column of its own: settle refuses
    such a start."""
    from jaxsph.physics import pressure

    p = np.asarray(pressure(config, np.asarray(rho, float)))
    return np.asarray(x, float)[:, 1] + p / (config.rho0 * config.g)


def _rest_residual(config: Config, params, walls, x, rho, table=None):
    """The largest |dv/dt| (m/s^2) of the fluid at rest at (x, rho), with ``table``
    (default: one built at x)."""
    s = State(x, jnp.zeros_like(x), rho)
    if table is None:
        table = neighbor_table(config, s, walls)
    return jnp.max(jnp.linalg.norm(rates(config, params, s, walls, table).velocity, axis=1))


_residual = jax.jit(_rest_residual, static_argnums=0)
# One compilation per config and precision serves the descent and its saddle probes.
_chunk = jax.jit(_fire_chunk, static_argnums=0, static_argnames="dt_max")


def _fresh(x, rho, dt):
    """A FIRE carry at (x, rho) at rest, with step dt and FIRE's initial mixing."""
    return (x, jnp.zeros_like(x), rho, dt, jnp.asarray(FIRE_ALPHA, x.dtype), jnp.asarray(0))


def settle(scene, *, jitter: float = JITTER, seed: int = 0, tol: float = TOL,
           max_iter: int = MAX_ITER, probe: bool = True, log=None,
           reuse: str | None = None, relaxed: str | None = None,
           densities: str = DEFAULT_DENSITIES):  # fmt: skip
    """The scene with its fluid settled into a stable equilibrium, at rest.

    jitter: the uniform random displacement (up to +-jitter dx in each component) of
    the initial positions before the descent, seeded by ``seed``; 0 keeps the lattice.
    tol: stop when the largest |dv/dt| is below it (m/s^2). probe: kick the result and
    relax again, leaving any saddle the descent stopped on (SADDLE_KICK); without it
    the lattice with jitter 0 settles into its unstable symmetric equilibrium. log: a
    callable for progress lines. max_iter bounds each descent.
    densities: how the densities move while the positions descend. 'hydrostatic'
    (the default, DEFAULT_DENSITIES): each particle takes the density of water at rest
    at its height (compressible_hydrostatic_density, whose bed pressure is the weight
    of the particle's column at the start, column_depths), and the positions move to
    where the discrete equations hold that pressure. The saddle probes then relax by
    continuity, so the result is a minimum of the energy they descend; where a probe
    moves the packing off a saddle, it relaxes again under the hydrostatic densities
    before the next probe. ValueError for a scene settled already. 'continuity': the
    densities follow the particles by the continuity equation, and the packing keeps
    whatever pressure its arrangement leaves (at nx = 10 the bed pressure scatters by
    2.4 % across seeds, at nx = 40 it reads 0.9 % high). DENSITIES.
    reuse: the HDF5 file of a run of this scene that started settled (jaxsph run, the
    stability matrix). Where its first frame is complete and it was settled with the
    same jitter and seed, that frame is the result, read instead of relaxed again: an
    interrupted run resumes without repeating a relaxation that takes an hour on the
    3D slab. Otherwise (no such file, no complete frame) the scene settles as without.
    relaxed: the HDF5 file of a float64 or mixed run of this tank that started settled
    with the same jitter and seed. Its first frame takes the place of the float64
    relaxation, which depends on the tank and not on the model: the 3D slab in another
    model without its 34 min relaxation. A float32 scene is then polished from it into
    an equilibrium of its own equations; relaxed itself, a float32 scene starts from the
    float32-rounded lattice, and so reaches another packing of the same seed.
    ValueError where the file records no such start.
    Returns (scene, Settled); the scene's meta records the settling under "settled".
    SettleError if a relaxation does not reach ``tol`` within ``max_iter``
    iterations, its neighbour table overflows, or the probes still find a saddle after
    MAX_ESCAPES escapes.
    """
    s = scene.state
    if float(np.max(np.abs(np.asarray(s.velocity)))) != 0.0:
        raise ValueError("settle needs water at rest: the scene's velocities must be 0")
    if not jitter >= 0:
        raise ValueError(f"jitter must be a number >= 0 (in dx), not {jitter}")
    if not tol > 0:
        raise ValueError(f"tol must be positive (m/s^2), not {tol}")
    if densities not in DENSITIES:
        raise ValueError(f"densities must be one of {', '.join(DENSITIES)}, not {densities!r}")
    if densities == "hydrostatic" and "settled" in scene.meta:
        raise ValueError("densities='hydrostatic' takes each column's depth from the scene's "
                         "own start, not from a scene settled already (densities="
                         "'continuity' settles it again)")  # fmt: skip
    dtype = s.position.dtype
    kept = None if reuse is None else _recorded(reuse, scene, jitter=jitter, seed=seed,
                                                densities=densities)  # fmt: skip
    if kept is not None and not isinstance(kept, str):
        x, rho, info = kept
        if log is not None:
            log(
                f"settle: the settled start of {reuse} ({info.iterations} iterations, "
                f"seed {info.seed}), read from its first frame"
            )
        return _settled_scene(scene, x, rho, info), info
    cfg = force_config(scene.config)
    start = [np.asarray(a) for a in (s.position, s.density, scene.walls)]
    # Only the wall force's constant acts at rest; it is taken in the scene's precision,
    # so that the packing is an equilibrium of the scene's own equations.
    prm = tuple(float(v) if k == "wall_k" else 0.0 for k, v in scene.params.as_dict().items())
    key = (cfg, prm, *(a.tobytes() for a in start), float(jitter), int(seed), float(tol),
           bool(probe), densities)  # fmt: skip
    if relaxed is not None:  # kept out of the cache: the file is not this call's relaxation
        x, rho, it, residual, escapes = _relaxed_start(relaxed, scene, jitter=jitter, seed=seed,
                                                       densities=densities)  # fmt: skip
        if log is not None:
            log(f"settle: the float64 relaxation of {relaxed}, read from its first frame")
        key = (key, relaxed)
    else:
        if key not in _CACHE:
            _CACHE[key] = _relax(cfg, prm, *start, jitter=jitter, seed=seed, tol=tol,
                                 max_iter=max_iter, probe=probe, log=log,
                                 densities=densities)  # fmt: skip
        x, rho, it, residual, escapes = _CACHE[key]
    if dtype != np.float64:
        pkey = (key, np.dtype(dtype).str)
        if pkey not in _CACHE:
            prm_s = Params(*(jnp.asarray(v, dtype) for v in prm))
            _CACHE[pkey] = _fire(cfg, prm_s, jnp.asarray(scene.walls, dtype),
                                 jnp.asarray(x, dtype), jnp.asarray(rho, dtype), tol=0.0,
                                 max_iter=POLISH_ITER, stall=POLISH_STALL)  # fmt: skip
        x, rho, extra, residual = _CACHE[pkey]
        it += extra
    drop = float(np.mean(np.asarray(s.position, float)[:, 1]) - np.mean(x[:, 1])) / cfg.dx
    info = Settled(iterations=it, residual=residual, jitter=float(jitter), seed=int(seed),
                   mean_drop_dx=drop, escapes=escapes, densities=densities)  # fmt: skip
    return _settled_scene(scene, x, rho, info), info


def start_problem(start, *, jitter: float, seed: int, densities: str,
                  float64: bool = False) -> str | None:  # fmt: skip
    """Why the recorded settled start ``start`` (io.settled_start) is not one settled
    with this jitter, seed and densities (and, with ``float64``, not a float64
    relaxation), or None where it is."""
    try:
        info = Settled(**start.fields)
    except TypeError:  # written by a version with other fields
        return "its settled start was recorded with other fields"
    if info.jitter != float(jitter):
        return f"settled with jitter {info.jitter:g}, not {jitter:g}"
    if info.seed != int(seed):
        return f"settled with seed {info.seed}, not {seed}"
    if str(info.densities) != densities:
        return f"settled with densities {info.densities}, not {densities}"
    if float64 and start.position.dtype != np.float64:
        return f"a {start.position.dtype} run: its start is not the float64 relaxation"
    return None


def _recorded(path: str, scene, *, jitter: float, seed: int, densities: str,
              float64: bool = False):  # fmt: skip
    """(x, rho, Settled) of the settled start recorded in the run file ``path``, or the
    reason it records none of this scene's fluid with this jitter, seed and densities
    (a str)."""
    from jaxsph import io

    start = io.settled_start(path)
    if start is None:
        return "it records no settled start in a complete first frame"
    why = start_problem(start, jitter=jitter, seed=seed, float64=float64, densities=densities)
    if why is not None:
        return why
    x, rho = start.position, start.density
    if x.shape != scene.state.position.shape or rho.shape != scene.state.density.shape:
        return f"its fluid is {x.shape[0]} particles, this tank's {scene.state.position.shape[0]}"
    return x, rho, Settled(**start.fields)


def _relaxed_start(path: str, scene, *, jitter: float, seed: int, densities: str):
    """settle's ``relaxed``: the float64 relaxation recorded in the run file ``path``,
    as _relax returns it, or ValueError naming what the file lacks."""
    kept = _recorded(path, scene, jitter=jitter, seed=seed, float64=True, densities=densities)
    if isinstance(kept, str):
        raise ValueError(
            f"{path} records no settled start of this tank with jitter {jitter:g}, seed "
            f"{seed} and densities {densities}: {kept}"
        )
    x, rho, info = kept
    return np.asarray(x), np.asarray(rho), info.iterations, info.residual, info.escapes


def _settled_scene(scene, x, rho, info: Settled):
    """``scene`` at rest at the settled positions x and densities rho."""
    s = scene.state
    dtype = s.position.dtype
    # The velocity keeps the scene's dtype (float32 under a mixed scene's float64 state).
    state = State(jnp.asarray(x, dtype), jnp.zeros(x.shape, s.velocity.dtype),
                  jnp.asarray(rho, dtype))  # fmt: skip
    meta = dict(scene.meta, settled=info._asdict())
    config = scene.config
    if config.n_solid and config.physics.obstacle == "summation":  # see boundary.py
        config = config.replace(solid_offset=boundary.summation_offsets(config, state,
                                                                        scene.walls))  # fmt: skip
    return dataclasses.replace(scene, config=config, state=state, meta=meta)


def _relax(cfg: Config, prm, x, rho, walls, *, jitter, seed, tol, max_iter, probe, log,
           densities):  # fmt: skip
    """FIRE from the start (x, rho, walls; prm the Params values) in float64, then the
    saddle probes if ``probe``: (x, rho, iterations, residual, escapes) as numpy arrays
    and numbers (escapes -1 without the probes). densities: settle's."""
    with jax.enable_x64(True):
        f64 = jnp.float64
        params = Params(*(jnp.asarray(v, f64) for v in prm))
        walls = jnp.asarray(walls, f64)
        x, rho = jnp.asarray(x, f64), jnp.asarray(rho, f64)
        start = float(_residual(cfg, params, walls, x, rho))
        if start > MAX_START_RESIDUAL * cfg.g:
            raise ValueError(f"settle needs water near rest: the largest |dv/dt| at the start is "
                             f"{start:.3g} m/s^2, above {MAX_START_RESIDUAL:g} g (a column with "
                             "a free side collapses; it does not settle)")  # fmt: skip
        depth = None
        if densities == "hydrostatic":
            depth = jnp.asarray(column_depths(cfg, x, rho), f64)
        key = jax.random.PRNGKey(seed)
        x = x + jitter * cfg.dx * jax.random.uniform(key, x.shape, f64, -1.0, 1.0)
        if depth is not None:
            rho = compressible_hydrostatic_density(cfg, x[:, 1], depth)
        x, rho, it, residual = _fire(cfg, params, walls, x, rho, tol=tol, max_iter=max_iter,
                                     log=log, depth=depth)  # fmt: skip
        _check_settled(residual, it, tol)
        if not probe:
            return x, rho, it, residual, -1
        for escapes in range(MAX_ESCAPES + 1):
            kicked = _kick(cfg, params, walls, x, rho, seed=SADDLE_SEED + seed + escapes)
            x2, rho2, extra, res2 = _fire(cfg, params, walls, *kicked, tol=tol,
                                          max_iter=max_iter)  # fmt: skip
            it += extra
            _check_settled(res2, it, tol)
            kick = np.max(np.linalg.norm(np.asarray(kicked[0]) - np.asarray(x), axis=1))
            moved = np.max(np.linalg.norm(x2 - np.asarray(x), axis=1))
            if log is not None:
                log(f"settle: saddle probe {escapes + 1}: the particles moved {moved / cfg.dx:.2g}"
                    f" dx after a kick of {kick / cfg.dx:.2g} dx")  # fmt: skip
            if moved <= SADDLE_RATIO * kick:  # a minimum: the particles fell back
                return x, rho, it, residual, escapes
            x, rho, residual = x2, rho2, res2
            if depth is not None:  # back to the hydrostatic densities from the new minimum
                rho2 = compressible_hydrostatic_density(cfg, x2[:, 1], depth)
                x, rho, extra, residual = _fire(cfg, params, walls, x2, rho2, tol=tol,
                                                max_iter=max_iter, depth=depth)  # fmt: skip
                it += extra
                _check_settled(residual, it, tol)
        raise SettleError(f"settle: still on a saddle after {MAX_ESCAPES} escapes "
                          f"({it} iterations)")  # fmt: skip


def _check_settled(residual: float, it: int, tol: float):
    """SettleError, naming the residual and the iterations, where the largest |dv/dt|
    at rest (m/s^2) has not fallen below tol."""
    if residual >= tol:
        raise SettleError(f"settle: the largest |dv/dt| is still {residual:.2e} m/s^2 "
                           f"after {it} iterations (tol {tol:g})")  # fmt: skip


def _kick(cfg: Config, params, walls, x, rho, *, seed: int):
    """(x, rho) displaced by the saddle probe's kick, uniform up to +-SADDLE_KICK dx in
    each component, the densities moved with it by the continuity equation (linear in
    the displacement, which enters as the velocity of one unit of time)."""
    x, rho = jnp.asarray(x), jnp.asarray(rho)
    d = SADDLE_KICK * cfg.dx * jax.random.uniform(jax.random.PRNGKey(seed), x.shape, x.dtype,
                                                  -1.0, 1.0)  # fmt: skip
    s = State(x, d, rho)
    drho = rates(cfg, params, s, walls, neighbor_table(cfg, s, walls)).density
    kicked = boundary.reflect_into_fluid_side(cfg, State(x + d, jnp.zeros_like(x), rho + drho))
    return kicked.position, kicked.density


def _fire(cfg: Config, params, walls, x, rho, *, tol, max_iter, log=None, stall=None,
          depth=None):  # fmt: skip
    """FIRE iterations in the arrays' precision until the largest |dv/dt| is below tol,
    for at most max_iter iterations, or (with ``stall``) until it has not fallen for
    that many chunks; ``depth`` as _fire_chunk's. Returns the best (x, rho) seen as
    numpy arrays, the iterations and that state's residual."""
    carry = _fresh(x, rho, jnp.asarray(cfg.dt, x.dtype))
    half_skin = 0.5 * (cfg.r_list - 2.0 * cfg.h)
    it, best, since = 0, (np.inf, x, rho), 0
    while it < max_iter:
        new, res, moved, flags = _chunk(cfg, params, walls, carry,
                                        dt_max=DT_MAX_OVER_DT * cfg.dt, depth=depth)  # fmt: skip
        if int(flags):
            raise SettleError(f"settle: the neighbour table overflowed (flags {int(flags)})")
        if float(moved) > half_skin:  # a table went stale: redo the chunk, slower
            carry = _fresh(carry[0], carry[2], 0.5 * carry[3])
            continue
        carry, it = new, it + CHUNK
        residual = float(res)
        if residual < best[0]:
            best, since = (residual, carry[0], carry[2]), 0
        else:
            since += 1
        if log is not None and it % (100 * CHUNK) == 0:
            log(f"settle: {it} iterations, largest |dv/dt| {residual:.2e} m/s^2")
        if residual < tol or (stall is not None and since >= stall):
            break
    return np.asarray(best[1]), np.asarray(best[2]), it, best[0]
