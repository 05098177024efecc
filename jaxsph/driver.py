"""The host loop: the only impure part of jaxsph.

It runs the compiled forward run (integrate.advance, which rebuilds the neighbour
table only when the skin needs it) chunk by chunk, and between chunks it
* handles neighbour-list overflow (grow the capacity, recompile, re-run the chunk) and
  a broken skin (re-run the chunk rebuilding before every step), saying so in the log;
* stops with a message naming step, time, particle and quantity when a value is not
  finite or a particle has left the tank;
* says so, once, when dt breaks one of section 3's step limits at the state reached
  (the limits depend on the flow, so a dt chosen at rest can break them later), and
  keeps each limit's largest dt / limit over the run (RunResult.dt_ratios);
* appends the front history and a frame to the HDF5 writer, if one is given;
* or continues an interrupted run from a Restart (io.Writer.resume reads one from the
  run's file), taking the same chunks, so the frames equal an uninterrupted run's.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jaxsph import gauges, integrate
from jaxsph.neighbors import Overflow
from jaxsph.physics import pressure
from jaxsph.scenes.base import Scene
from jaxsph.state import Config, Physics, State


class SimulationError(RuntimeError):
    """A run stopped because the state became invalid; the message says where."""


def hard_front(config: Config, state: State):
    """Surge front x (m) from the inner face of the left wall: max fluid x + dx / 2."""
    return jnp.max(state.position[:, 0]) + 0.5 * config.dx


class _Observe:
    """observe(config, state) for integrate.advance: the front, the largest speed and
    the gauges' values (G,); hashable, so it is a static argument."""

    def __init__(self, gauges: tuple):
        self.gauges = tuple(gauges)

    def __call__(self, config: Config, state: State):
        vmax = jnp.max(jnp.linalg.norm(state.velocity, axis=-1))
        return hard_front(config, state), vmax, gauges.evaluate(config, state, gauges=self.gauges)

    def __hash__(self):
        return hash(("observe", self.gauges))

    def __eq__(self, other):
        return isinstance(other, _Observe) and other.gauges == self.gauges


@dataclasses.dataclass
class RunResult:
    scene: Scene  # with the final config (capacities may have grown)
    state: State
    front_t: np.ndarray
    front_x: np.ndarray
    n_steps: int
    t_end: float
    compile_s: float
    run_s: float
    log: list[str]
    frames: list[dict] = dataclasses.field(default_factory=list)
    reruns: int = 0  # chunks run again after an overflow or a broken skin
    n_builds: int = 0  # neighbour-table builds, re-run chunks included
    #: the largest dt / limit over the run, per integrate.LIMITS (acoustic, force,
    #: viscous); above 1 the step broke that limit.
    dt_ratios: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    first_step: int = 0  # the step it started from (> 0 for a resumed run)
    #: each gauge's values (scene.gauges) at the times front_t: {name: (M,) array}
    gauges: dict = dataclasses.field(default_factory=dict)

    @property
    def particle_steps_per_s(self) -> float:
        steps = self.n_steps - self.first_step
        return self.scene.config.n_fluid * steps / max(self.run_s, 1e-12)


def adapt(config: Config, flags: int) -> tuple[Config, str]:
    """The config to re-run with after overflow ``flags`` (an int or neighbors.Overflow),
    and what changed (one line, naming the flag).

    Raises SimulationError when the run cannot be saved by re-running: the skin is
    exceeded at a rebuild every step, or a capacity has grown past what water at rest
    could need (particles clumping).
    """
    new, what = _grow(config, Overflow(int(flags)))
    _check_crowding(new)
    return new, what


def _grow(config: Config, flags: Overflow) -> tuple[Config, str]:
    # One capacity at a time, so the message names the flag that grew it.
    if flags & Overflow.CELL:
        new = config.replace(cell_cap=int(math.ceil(config.cell_cap * 1.5)) + 1)
        return new, f"{Overflow.CELL}: cell capacity {config.cell_cap} -> {new.cell_cap}"
    if flags & Overflow.NEIGHBOR:
        new = config.replace(k_cap=int(math.ceil(config.k_cap * 1.3)) + 1)
        return new, f"{Overflow.NEIGHBOR}: neighbour capacity {config.k_cap} -> {new.k_cap}"
    if flags & Overflow.WALL_ROWS:
        rows = min(config.n_fluid, 2 * config.wall_rows)  # grows as water spreads: x2
        new = config.replace(wall_rows=rows)
        return new, f"{Overflow.WALL_ROWS}: wall-table rows {config.wall_rows} -> {rows}"
    if flags & Overflow.WALL_NEIGHBOR:
        new = config.replace(kw_cap=int(math.ceil(config.kw_cap * 1.3)) + 1)
        return new, (
            f"{Overflow.WALL_NEIGHBOR}: wall-neighbour capacity {config.kw_cap} -> {new.kw_cap}"
        )
    if flags & Overflow.SOLID_NEIGHBOR:
        new = config.replace(ks_cap=int(math.ceil(config.ks_cap * 1.3)) + 1)
        return new, (
            f"{Overflow.SOLID_NEIGHBOR}: obstacle-neighbour capacity {config.ks_cap} -> "
            f"{new.ks_cap}"
        )
    if flags & Overflow.GHOST:
        caps = tuple(min(config.n_fluid, int(math.ceil(c * 1.5)) + 1) for c in config.ghost_caps)
        new = config.replace(ghost_caps=caps)
        return new, f"{Overflow.GHOST}: ghost slots {sum(config.ghost_caps)} -> {sum(caps)}"
    new = config.replace(rebuild_every=max(1, config.rebuild_every // 2))
    if new.rebuild_every == config.rebuild_every:
        raise SimulationError("skin exceeded with a rebuild every step: dt is too large")
    return new, (
        f"{Overflow.SKIN_EXCEEDED}: rebuild every {config.rebuild_every} -> "
        f"{new.rebuild_every} steps"
    )


#: Capacities may grow to this multiple of what water near rest density can put in a
#: run of cells ((2 reach + 1) (cell / dx)^d) or in a neighbourhood (the ball of radius
#: r_list, in units of dx^d); beyond it particles are clumping and the run is unstable.
MAX_CROWDING = 6.0


def _unstable_hint(ph: Physics) -> str:
    """The end of an unstable run's message: the remedy that carried such runs of
    docs/stability.md through, where the physics is one they needed it for ('' where
    none is known)."""
    if ph.xsph and (ph.integrator, ph.continuity) != ("verlet", "xsph"):
        # The clumping dam breaks (eps = 1; C_S = 0 at Martin & Moyce's scale) to 1 s.
        return (
            "; --integrator verlet --continuity xsph carried such runs through "
            "(docs/stability.md, extreme settings)"
        )
    if ph.xsph and not (ph.les or ph.artificial or ph.density_diffusion != "none"):
        # The `xsph` model's dam break, which stops at 2.5 s without either.
        return (
            "; the xsph model damps no particle-scale motion: density diffusion "
            "(Physics.density_diffusion 'fourtakis') carried its dam break to 10 s with "
            "the front within 1 %, and a small artificial viscosity (--stabilise, or "
            "Physics.artificial with alpha 0.01) carried it to rest (docs/stability.md, "
            "the dam break to 10 s)"
        )
    return ""


def _check_crowding(config: Config) -> None:
    d = config.dim
    per_cell = (2 * config.grid.reach + 1) * (config.grid.cell / config.dx) ** d
    ball = (math.pi if d == 2 else 4.0 * math.pi / 3.0) * (config.r_list / config.dx) ** d
    hint = _unstable_hint(config.physics)
    for name, limit in (("cell_cap", per_cell), ("k_cap", ball)):
        if getattr(config, name) > MAX_CROWDING * limit:
            raise SimulationError(
                f"particles are clumping ({name} grew to {getattr(config, name)}, over "
                f"{MAX_CROWDING:g} times what water at rest density needs); the run is "
                f"unstable{hint}"
            )


def _divisor(n: int, at_most: int) -> int:
    """The largest divisor of n that is <= at_most."""
    return max(r for r in range(1, at_most + 1) if n % r == 0)


def as_stored(position, value) -> np.ndarray:
    """``value`` (a face's coordinate, or several) rounded to the precision ``position``
    is stored in, as float64: a float32 particle on a face at float32(value) is on it,
    although that number may exceed value."""
    kind = position.dtype if np.issubdtype(position.dtype, np.floating) else np.float64
    return np.asarray(value, kind).astype(float)


def outside_tank(meta: dict, position, *, tol: float) -> np.ndarray:
    """(N,) bool: the particles farther than ``tol`` (m) beyond a face of the tank that
    ``meta`` describes (x in [0, tank_length], y >= 0, and z in [0, tank_width] in 3D),
    each face placed in the positions' own precision (as_stored)."""
    x = np.asarray(position)
    length = as_stored(x, meta["tank_length"])
    width = as_stored(x, meta["tank_width"]) if x.shape[1] == 3 else None
    x = x.astype(float)
    out = (x[:, 0] < -tol) | (x[:, 0] > length + tol) | (x[:, 1] < -tol)
    if width is not None:
        out |= (x[:, 2] < -tol) | (x[:, 2] > width + tol)
    return out


def check_state(scene: Scene, state: State, *, step: int, t: float) -> None:
    """Raise SimulationError naming the first non-finite value or escaped particle."""
    for name in ("position", "velocity", "density"):
        a = np.asarray(getattr(state, name))
        bad = ~np.isfinite(a.reshape(a.shape[0], -1)).all(axis=1)
        if bad.any():
            i = int(np.argmax(bad))
            raise SimulationError(
                f"step {step} (t = {t:.4f} s): particle {i} has a non-finite {name}"
            )
    m = scene.meta
    if "tank_length" not in m:
        return
    x = np.asarray(state.position)
    out = outside_tank(m, x, tol=scene.config.dx)
    if out.any():
        i = int(np.argmax(out))
        raise SimulationError(
            f"step {step} (t = {t:.4f} s): particle {i} left the tank at position "
            f"{np.array2string(x[i], precision=4)} m"
        )


@dataclasses.dataclass(frozen=True)
class Restart:
    """Where a resumed run starts: the state after ``step`` steps, and what the run had
    learnt by then (io.Writer.resume reads it from a run's file).

    state: fluid State at that step (full precision); config: the scene's Config with
    the capacities and rebuild interval grown so far; dt_ratios: the largest dt / limit
    so far, (3,) in integrate.LIMITS order; front_t, front_x: the front history so far
    (s, m), ending at this step; gauges: the gauges' values at front_t, (M, G).
    """

    state: State
    step: int
    config: Config
    dt_ratios: np.ndarray
    front_t: np.ndarray
    front_x: np.ndarray
    gauges: np.ndarray | None = None


def chunking(config: Config, save_every: float) -> tuple[int, int]:
    """(steps per chunk, steps per observation interval) for frames every ``save_every``.

    A chunk is a whole number of observation intervals (the scene's rebuild_every
    steps, the front history's resolution): the largest divisor of the chunk's steps
    not above it; where that would more than halve it, the chunk is shortened to
    whole intervals instead, so the output interval stays <= save_every.
    """
    chunk_steps = max(1, int(round(save_every / config.dt)))
    every = min(config.rebuild_every, chunk_steps)
    divisor = _divisor(chunk_steps, every)
    if 2 * divisor >= every:
        every = divisor
    else:
        chunk_steps -= chunk_steps % every
    return chunk_steps, every


def simulate(
    scene: Scene,
    *,
    t_end: float,
    save_every: float = 0.02,
    writer=None,
    progress: bool = False,
    log: Callable[[str], None] | None = None,
    keep_frames: bool = False,
    start: Restart | None = None,
) -> RunResult:
    """Run ``scene`` to ``t_end`` (rounded up to whole chunks of ``save_every``).

    writer: an io.Writer that receives the front and the gauges (scene.gauges, at the
    front's times: RunResult.gauges) after every chunk and a frame every ``save_every``,
    and at the end the attributes n_steps, t_end, compile_s, run_s and dt_over_*_limit;
    keep_frames: also keep those frames in memory (RunResult.frames: dicts of t and
    fluid position, velocity, density as numpy arrays), for notebooks.
    start: go on from a Restart (a frame of an earlier run of the same scene with the
    same save_every) instead of the scene's initial state. The chunks are those of
    the run from the start, so the frames and the front equal an uninterrupted run's;
    frames and front points before start.step are not written again, and
    RunResult.frames holds only the new frames.

    The neighbour table is rebuilt when a particle could otherwise move more than half
    the skin before the next step (integrate.advance), so fast phases (the dam-break
    jet) rebuild often and slow ones seldom. A chunk in which a particle still passed
    half the skin is re-run rebuilding before every step; overflowing capacities grow
    and the chunk is re-run.
    """
    if not t_end > 0:
        raise ValueError(f"t_end must be positive, not {t_end}")
    if not save_every > 0:
        raise ValueError(f"save_every must be positive, not {save_every}")
    config = scene.config
    messages: list[str] = []

    def say(msg: str) -> None:
        messages.append(msg)
        if log:
            log(msg)

    # The chunks come from the scene's own config, not a restart's grown one, so a
    # resumed run takes the same chunks as the run it continues.
    chunk_steps, every = chunking(config, save_every)
    n_obs = chunk_steps // every
    n_chunks = max(1, int(math.ceil(t_end / (chunk_steps * config.dt) - 1e-9)))
    walls = np.asarray(scene.walls)

    kept: list[dict] = []

    def frame(state: State, step: int) -> None:
        t = step * config.dt
        if keep_frames:
            kept.append(dict(t=t, position=np.asarray(state.position),
                             velocity=np.asarray(state.velocity),
                             density=np.asarray(state.density)))  # fmt: skip
        if writer is None:
            return
        pos = np.concatenate([np.asarray(state.position), walls])
        vel = np.concatenate([np.asarray(state.velocity), np.zeros_like(walls)])
        rho = np.concatenate([np.asarray(state.density), np.full(len(walls), config.rho0)])
        writer.add_frame(
            t,
            position=pos,
            velocity=vel,
            density=rho,
            pressure=np.asarray(pressure(config, jnp.asarray(rho))),
            step=step,
            config=config,
            dt_ratios=worst,
        )

    compiled: dict = {}
    observe = _Observe(scene.gauges)

    def runner(cfg: Config, every_step: bool):
        margin = math.inf if every_step else integrate.REBUILD_MARGIN
        key = (cfg, margin)
        if key not in compiled:
            t0 = time.perf_counter()
            fn = jax.jit(integrate.advance, static_argnames=("config", "n_obs", "obs_every",
                                                             "observe", "margin"))  # fmt: skip
            kw = dict(n_obs=n_obs, obs_every=every, observe=observe, margin=margin)
            compiled[key] = fn.lower(cfg, scene.params, state, scene.walls, **kw).compile()
            timing["compile"] += time.perf_counter() - t0
        return compiled[key]

    timing = {"compile": 0.0, "run": 0.0}
    reruns = builds = 0
    if start is None:
        worst = np.zeros(len(integrate.LIMITS))
        state, step = scene.state, 0
        front_t, front_x = [np.zeros(1)], [np.asarray([float(hard_front(config, state))])]
        gauge_v = [np.asarray(gauges.evaluate(config, state, gauges=scene.gauges), float)[None]]
        if writer is not None:
            writer.add_front(front_t[0], front_x[0], gauges=gauge_v[0])
        frame(state, 0)
    else:
        if start.step % chunk_steps:
            raise ValueError(
                f"the restart's step {start.step} is not a whole number of chunks of "
                f"{chunk_steps} steps: save_every differs from the interrupted run's"
            )
        config, state, step = start.config, start.state, start.step
        worst = np.asarray(start.dt_ratios, float)
        front_t, front_x = [np.asarray(start.front_t)], [np.asarray(start.front_x, float)]
        n_g = len(scene.gauges)
        gauge_v = [np.zeros((0, n_g)) if start.gauges is None else np.asarray(start.gauges)]
    first_step = step
    todo = max(0, n_chunks - step // chunk_steps)
    bar = _progress(todo * chunk_steps) if progress else None
    try:
        for _ in range(todo):
            every_step = False
            while True:
                fn = runner(config, every_step)
                t0 = time.perf_counter()
                new, (fx, vmax, gv), flags, n_builds, ratios = fn(scene.params, state, scene.walls)
                fx, ratios = np.asarray(fx), np.asarray(ratios, float)
                timing["run"] += time.perf_counter() - t0
                flags, builds = Overflow(int(flags)), builds + int(n_builds)
                if not flags:
                    break
                reruns += 1
                where = f"step {step} (t = {step * config.dt:.4f} s)"
                if flags == Overflow.SKIN_EXCEEDED:
                    if every_step:
                        raise SimulationError(
                            f"{where}: a particle moved more than half the skin in one step; "
                            f"dt is too large{_unstable_hint(config.physics)}"
                        )
                    every_step = True
                    say(f"step {step}: {flags}: a particle outran the skin; re-running the "
                        "chunk with a rebuild before every step")  # fmt: skip
                    continue
                try:
                    config, what = adapt(config, flags & ~Overflow.SKIN_EXCEEDED)
                except SimulationError as e:
                    raise SimulationError(f"{where}: {flags}: {e}") from None
                say(f"step {step}: {what}; re-running the chunk")
            t_obs = (step + every * np.arange(1, n_obs + 1)) * config.dt
            broken = np.argwhere(ratios > 1.0)
            if len(broken) and not (worst > 1.0).any():
                i, k = broken[0]
                say(f"t = {t_obs[i]:.4f} s: dt {config.dt:g} s breaks the {integrate.LIMITS[k]} "
                    f"step limit (dt / limit {ratios[i, k]:.2f}); the run goes on, but pass a "
                    "smaller dt to trust it")  # fmt: skip
            worst = np.maximum(worst, ratios.max(axis=0))
            step += chunk_steps
            check_state(scene, new, step=step, t=step * config.dt)
            state = new
            front_t.append(t_obs)
            front_x.append(fx.astype(float))
            gauge_v.append(np.asarray(gv, float))
            if writer is not None:
                writer.add_front(t_obs, fx, gauges=gauge_v[-1])
            frame(state, step)
            if bar is not None:
                bar.update(chunk_steps)
                bar.set_postfix(
                    front=f"{fx[-1] / scene.meta.get('L', 1.0):.2f}L", vmax=f"{float(vmax[-1]):.2f}"
                )
    finally:
        if bar is not None:
            bar.close()
    if writer is not None:
        ratios = {f"dt_over_{k}_limit": float(r)
                  for k, r in zip(integrate.LIMITS, worst, strict=True)}  # fmt: skip
        writer.set_attrs(n_steps=step, t_end=step * config.dt, compile_s=timing["compile"],
                         run_s=timing["run"], **ratios)  # fmt: skip
    return RunResult(
        scene=dataclasses.replace(scene, config=config),
        state=state,
        front_t=np.concatenate(front_t),
        front_x=np.concatenate(front_x),
        gauges=dict(zip((g.name for g in scene.gauges), np.concatenate(gauge_v).T, strict=True)),
        n_steps=step,
        t_end=step * config.dt,
        compile_s=timing["compile"],
        run_s=timing["run"],
        log=messages,
        frames=kept,
        reruns=reruns,
        n_builds=builds,
        dt_ratios=worst,
        first_step=first_step,
    )


def _progress(total: int):
    from tqdm.auto import tqdm

    return tqdm(total=total, unit="step", dynamic_ncols=True)
