"""The calibration loss: mean squared Z error of the simulated front against data.

    loss(theta) = sum_i w_i (Z_sim(t_i - t0) - Z_i)^2 / sum_i w_i

Z_sim is the soft front (front.py) sampled after every neighbour-list block of the
rollout and interpolated linearly in time; t0 (s) is the gate-removal delay of the
experiment (the simulation at t - t0 is compared with the data at t). Points whose
front is past Z_WINDOW (near the far wall) and, optionally, points before ``t_min``
are left out. Gradients flow to C_S, eps and t0 through the whole rollout, which is
rematerialised (jaxsph.integrate.rollout).

[decision] When t0 is fitted it is *profiled out*: t0 only moves the times at which
the stored front history is read, so for every C_S the best t0 is found exactly from
that history (``best_shift``, no extra simulation) and the loss is the minimum over
t0. The optimiser then walks in C_S (and eps) alone. Fitted jointly by gradient
steps, C_S and t0 trade against each other along a shallow valley (a slower front,
or a later start) and different starts stopped at different points of it. By the
envelope theorem, the gradient of the profiled loss in C_S is the partial derivative
at the best t0, which AD gives with t0 held fixed.

C_S can also be passed as ``cs2`` = C_S^2: the eddy viscosity is linear in it, so the
derivative is finite and non-zero at C_S = 0, where the one in C_S vanishes.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from calibrate.data import Z_WINDOW, Dataset
from calibrate.front import make_observer
from jaxsph.integrate import rollout
from jaxsph.scenes.base import Scene

FIT_NAMES = ("cs", "eps", "t0")
#: Physical bounds: the optimiser is projected back into them after every step.
# [decision] t0 >= 0: removing the gate can only delay the experiment against the
# simulation's instantaneous release; a negative t0 would let a front that is too slow
# hide behind an experiment that started early.
BOUNDS = {"cs": (0.0, 0.4), "eps": (0.0, 1.0), "t0": (0.0, 0.05)}
BOUNDS["cs2"] = (0.0, BOUNDS["cs"][1] ** 2)
#: The C_S a scan's --values may take. A scan projects nothing, so it may look past the
#: optimiser's bound: where a profile is still falling at 0.4 (the Koshizuka & Oka front at
#: nx = 40, docs/calibration.md) only a wider scan says where it turns.
SCAN_CS = (0.0, 1.0)
#: Points of the t0 grid that best_shift searches before its parabolic refinement.
SHIFT_GRID = 401


#: The model's resolution error (sd, in dx) of its front and height against a continuum
#: experiment: a particle front is quantised to the spacing, taken as uniform over one
#: dx (1 / sqrt(12), the convention of the datasets' rounding errors). Not applied to
#: a twin, whose data the same lattice made.
RESOLUTION_ERROR = 1.0 / math.sqrt(12.0)


@dataclasses.dataclass(frozen=True)
class Problem:
    """A calibration problem: a scene, a dataset, and how the front is compared."""

    scene: Scene
    data: Dataset
    t_min: float = 0.0
    weights: tuple[float, ...] | None = None
    tau_dx: float = 0.5
    t0_range: tuple[float, float] = BOUNDS["t0"]
    profile_t0: bool = False  # the loss uses the best t0 for the history (best_shift)
    # The ensemble likelihood (calibrate.likelihood) instead of the mean square:
    likelihood: bool = False
    observables: tuple[str, ...] = ("front",)
    members: int = 1
    jitter: float = 0.0  # in units of dx (jaxsph.ensemble.replicate)
    seed: int = 0
    front: str = "soft"  # front.FRONTS
    front_count: int = 0  # particles ahead of the "quantile" front
    z_max: float = Z_WINDOW  # front points beyond this Z are left out (Dataset.window)
    # The model's front and height are quantised to the particle spacing: the likelihood
    # adds an error of this many dx (sd) to each of their points (RESOLUTION_ERROR).
    resolution_error: float = 0.0
    # observables may also name the scene's gauges (scene.gauges) whose series the
    # dataset holds (Dataset.with_gauges); the likelihood compares them.

    @property
    def window(self) -> Dataset:
        return self.data.window(t_min=self.t_min, z_max=self.z_max)

    @property
    def t_last(self) -> float:
        """The last data time (s) of the observed series in the window."""
        return max(float(s.t[-1]) for s in self.window.series(self.observables) if len(s.t))

    @property
    def n_blocks(self) -> int:
        c = self.scene.config
        t_end = self.t_last - min(self.t0_range[0], 0.0) + 0.005
        n = int(math.ceil(t_end / (c.dt * c.rebuild_every)))
        # Round up to inner * outer blocks with inner ~ sqrt(n): the rollout's two-level
        # checkpointing needs a divisor near sqrt(n) (a prime n would have none).
        inner = math.isqrt(n - 1) + 1
        return inner * -(-n // inner)

    @property
    def t_end(self) -> float:
        c = self.scene.config
        return self.n_blocks * c.dt * c.rebuild_every


def front_history(problem: Problem, params):
    """(times (B+1,), soft front x (B+1,), overflow flags) for the given Params."""
    sc = problem.scene
    c = sc.config
    observe = make_observer(problem.tau_dx)
    x0 = observe(c, sc.state)
    _, xs, flags = rollout(
        c, params, sc.state, sc.walls, n_blocks=problem.n_blocks, observe=observe
    )
    t = c.dt * c.rebuild_every * jnp.arange(problem.n_blocks + 1, dtype=xs.dtype)
    return t, jnp.concatenate([x0[None], xs]), flags


def loss_from_history(problem: Problem, t, x, t0):
    d = problem.window
    w = jnp.ones(len(d.T)) if problem.weights is None else jnp.asarray(problem.weights)
    z = jnp.interp(jnp.asarray(d.t, x.dtype) - t0, t, x) / d.L
    err = z - jnp.asarray(d.Z, x.dtype)
    return jnp.sum(w * err**2) / jnp.sum(w)


def best_shift(problem: Problem, t, x):
    """The t0 in ``problem.t0_range`` (s) that minimises the loss for the front history
    (t, x): a grid search refined by a parabola through the three best grid points.
    The loss is piecewise quadratic in t0, so this is exact to well under the grid
    step (0.125 ms for the default 50 ms range). No gradient flows through it."""
    t, x = jax.lax.stop_gradient(t), jax.lax.stop_gradient(x)
    return minimise_t0(problem, lambda s: loss_from_history(problem, t, x, s), x.dtype)


def minimise_t0(problem: Problem, f, dtype):
    """argmin of the scalar function f(t0) over ``problem.t0_range``: best_shift's grid
    of SHIFT_GRID points refined by a parabola through the three best."""
    grid = jnp.linspace(*problem.t0_range, SHIFT_GRID, dtype=dtype)
    vals = jax.vmap(f)(grid)
    j = jnp.clip(jnp.argmin(vals), 1, SHIFT_GRID - 2)
    lo, mid, hi = vals[j - 1], vals[j], vals[j + 1]
    curv = lo - 2.0 * mid + hi
    step = grid[1] - grid[0]
    offset = jnp.where(curv > 0, 0.5 * (lo - hi) / jnp.where(curv > 0, curv, 1.0), 0.0)
    return jnp.clip(grid[j] + step * jnp.clip(offset, -1.0, 1.0), grid[0], grid[-1])


#: Added to C_S^2 before the square root when fitting in cs2 (C_S error < 1e-6).
CS2_FLOOR = 1e-12


def make_loss(problem: Problem):
    """loss(theta) -> (loss, aux), theta a dict of scalars: t0 and any Params fields
    (cs, eps, alpha, nu, ...), or cs2 = C_S^2 in place of cs. Parameters not in theta
    keep the scene's values; t0 defaults to 0, or to best_shift when
    ``problem.profile_t0``. aux = {"flags": overflow bits, "t0": the t0 used}.
    With ``problem.likelihood`` it is the ensemble negative log-likelihood
    (calibrate.likelihood.make_nll), with the same signature.
    """
    if problem.likelihood:
        from calibrate.likelihood import make_nll

        return make_nll(problem)

    def loss(theta):
        params = problem.scene.params
        upd = {k: v for k, v in theta.items() if k not in ("t0", "cs2")}
        if "cs2" in theta:  # sqrt(cs2 + tiny)^2 = cs2 + tiny: linear, safe at 0
            upd["cs"] = jnp.sqrt(theta["cs2"] + CS2_FLOOR)
        params = params._replace(**upd)
        t, x, flags = front_history(problem, params)
        if problem.profile_t0:
            t0 = best_shift(problem, t, x)
        else:
            t0 = theta.get("t0", jnp.zeros((), x.dtype))
        return loss_from_history(problem, t, x, t0), {"flags": flags, "t0": t0}

    return loss


#: How the fits differentiate the loss: reverse mode (jax.grad through the
#: rematerialised rollout, the default) or forward mode (one JVP per parameter, batched).
AD_MODES = ("reverse", "forward")


def value_and_grad(problem: Problem, mode: str = "reverse"):
    """jit-compiled theta -> ((loss, aux), grads).

    mode "reverse": jax.value_and_grad through the rollout, which rematerialises each
    step in the backward pass; its cost does not grow with the number of parameters.
    mode "forward": the same derivatives from forward-mode JVPs, one tangent per entry
    of theta, vmapped, with the loss as their common primal: no backward pass and no
    stored states. A profiled t0 is not in theta, so the default fit (C_S alone) takes
    one JVP (2D nx = 10 `les`, float64: 3.6 s against 8.0 s for reverse mode, equal to
    1e-14; measured in one process).
    """
    if mode not in AD_MODES:
        raise ValueError(f"unknown AD mode {mode!r}; choose {' or '.join(AD_MODES)}")
    loss = make_loss(problem)
    if mode == "reverse":
        return jax.jit(jax.value_and_grad(loss, has_aux=True))

    def forward(theta):
        names = sorted(theta)
        eye = jnp.eye(len(names), dtype=jnp.result_type(*theta.values()))
        tangents = {k: eye[i] for i, k in enumerate(names)}

        def jvp(tangent):
            return jax.jvp(loss, (theta,), (tangent,), has_aux=True)

        (val, dval, aux) = jax.vmap(jvp, out_axes=(None, 0, None))(tangents)
        return (val, aux), {k: dval[i] for i, k in enumerate(names)}

    return jax.jit(forward)


def adapt_scene(scene: Scene, flags, *, log=None) -> Scene | None:
    """None if ``flags`` (any shape) show no overflow; else the scene to re-run with
    (capacity grown or rebuild interval halved, as jaxsph.driver.adapt decides)."""
    from jaxsph.driver import adapt

    f = int(np.bitwise_or.reduce(np.asarray(flags).ravel().astype(np.int64)))
    if not f:
        return None
    config, what = adapt(scene.config, f)
    if log:
        log(f"re-running: {what}")
    return dataclasses.replace(scene, config=config)


class Adaptive:
    """A compiled function of a Problem (or a Scene) that follows the driver's
    capacity growth.

    ``Adaptive(build, problem, flags)(*args)`` calls ``build(problem)(*args)``; while
    ``flags(output)`` reports an overflow it adapts the scene (adapt_scene), builds
    the function again for the new problem (a recompile) and repeats the call. The
    built function is kept for later calls, so a fit compiles once per scene.
    """

    def __init__(self, build, problem, flags, log=None):
        self.build, self.problem, self.flags, self.log = build, problem, flags, log
        self.fn = build(problem)

    def __call__(self, *args):
        while True:
            out = self.fn(*args)
            p = self.problem
            scene = p.scene if isinstance(p, Problem) else p
            new = adapt_scene(scene, self.flags(out), log=self.log)
            if new is None:
                return out
            self.problem = dataclasses.replace(p, scene=new) if isinstance(p, Problem) else new
            self.fn = self.build(self.problem)


def run_adapting(fn, problem_or_scene, *args, log=None):
    """Call fn(p, *args) -> (result, flags), re-running with an adapted scene while the
    neighbour list overflows. p is a Problem or a Scene. Returns (result, p)."""
    run = Adaptive(lambda p: lambda *a: fn(p, *a), problem_or_scene, lambda out: out[1], log)
    out, _ = run(*args)
    return out, run.problem


def checked_front_history(problem: Problem, params):
    """front_history, re-run with an adapted scene while the neighbour list overflows.

    Returns (t, x, problem actually used) as numpy arrays and a Problem.
    """

    def run(pb):
        t, x, flags = front_history(pb, params)
        return (np.asarray(t), np.asarray(x)), flags

    (t, x), pb = run_adapting(run, problem)
    return t, x, pb
