"""The calibration loss: mean squared Z error of the simulated front against data.

    loss(theta) = sum_i w_i (Z_sim(t_i - t0) - Z_i)^2 / sum_i w_i

Z_sim is the soft front (front.py) sampled after every neighbour-list block of the
rollout and interpolated linearly in time; t0 (s) is the gate-removal delay of the
experiment (the simulation at t - t0 is compared with the data at t). Points whose
front is past Z_WINDOW (near the far wall) and, optionally, points before ``t_min``
are left out. Gradients flow to C_S, eps and t0 through the whole rollout, which is
rematerialised (jaxsph.integrate.rollout).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from calibrate.data import Dataset
from calibrate.front import make_observer
from jaxsph.integrate import rollout
from jaxsph.scenes.base import Scene

FIT_NAMES = ("cs", "eps", "t0")
#: Physical bounds: the optimiser is projected back into them after every step.
BOUNDS = {"cs": (0.0, 0.4), "eps": (0.0, 1.0), "t0": (-0.05, 0.05)}


@dataclasses.dataclass(frozen=True)
class Problem:
    """A calibration problem: a scene, a dataset, and how the front is compared."""

    scene: Scene
    data: Dataset
    t_min: float = 0.0
    weights: tuple[float, ...] | None = None
    tau_dx: float = 0.5
    max_shift: float = BOUNDS["t0"][1]

    @property
    def window(self) -> Dataset:
        return self.data.window(t_min=self.t_min)

    @property
    def n_blocks(self) -> int:
        c = self.scene.config
        t_end = float(self.window.t[-1]) + self.max_shift + 0.005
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
    _, xs, flags = rollout(c, params, sc.state, sc.walls, problem.n_blocks, observe, True)
    t = c.dt * c.rebuild_every * jnp.arange(problem.n_blocks + 1, dtype=xs.dtype)
    return t, jnp.concatenate([x0[None], xs]), flags


def loss_from_history(problem: Problem, t, x, t0):
    d = problem.window
    w = jnp.ones(len(d.T)) if problem.weights is None else jnp.asarray(problem.weights)
    z = jnp.interp(jnp.asarray(d.t, x.dtype) - t0, t, x) / d.L
    err = z - jnp.asarray(d.Z, x.dtype)
    return jnp.sum(w * err**2) / jnp.sum(w)


def make_loss(problem: Problem):
    """loss(theta) -> (loss, flags), theta a dict of scalars: t0 and any Params fields
    (cs, eps, alpha, nu, ...). Parameters not in theta keep the scene's values; t0
    defaults to 0.
    """

    def loss(theta):
        params = problem.scene.params
        upd = {k: v for k, v in theta.items() if k != "t0"}
        params = params._replace(**upd)
        t, x, flags = front_history(problem, params)
        t0 = theta.get("t0", jnp.zeros((), x.dtype))
        return loss_from_history(problem, t, x, t0), flags

    return loss


def value_and_grad(problem: Problem):
    """jit-compiled theta -> ((loss, flags), grads)."""
    return jax.jit(jax.value_and_grad(make_loss(problem), has_aux=True))


def adapt_scene(scene: Scene, flags, log=None) -> Scene | None:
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


def run_adapting(fn, problem_or_scene, *args, log=None):
    """Call fn(p, *args) -> (result, flags), re-running with an adapted scene while the
    neighbour list overflows. p is a Problem or a Scene. Returns (result, p)."""
    p = problem_or_scene
    while True:
        out, flags = fn(p, *args)
        scene = p.scene if isinstance(p, Problem) else p
        new = adapt_scene(scene, flags, log)
        if new is None:
            return out, p
        p = dataclasses.replace(p, scene=new) if isinstance(p, Problem) else new


def checked_front_history(problem: Problem, params):
    """front_history, re-run with an adapted scene while the neighbour list overflows.

    Returns (t, x, problem actually used) as numpy arrays and a Problem.
    """

    def run(pb):
        t, x, flags = front_history(pb, params)
        return (np.asarray(t), np.asarray(x)), flags

    (t, x), pb = run_adapting(run, problem)
    return t, x, pb
