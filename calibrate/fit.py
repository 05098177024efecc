"""Gradient-based fitting of C_S (and eps, t0) with optax, within physical bounds."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

from calibrate.loss import BOUNDS, Problem, adapt_scene, value_and_grad

#: Typical size of each parameter: the optimiser works in units of these.
SCALES = {"cs": 0.05, "eps": 0.1, "t0": 0.02}


@dataclasses.dataclass
class FitResult:
    theta: dict[str, float]
    loss_initial: float
    loss_final: float
    history: list[dict]
    seconds: float


def fit(
    problem: Problem,
    theta0: dict[str, float],
    *,
    iterations: int = 20,
    learning_rate: float = 0.3,
    callback: Callable[[dict], None] | None = None,
) -> FitResult:
    """Adam on theta / SCALES, projected into BOUNDS after every step.

    Returns the best iterate seen (lowest loss), the losses and the full history.
    """
    names = sorted(theta0)
    for k in names:
        if k not in BOUNDS:
            raise ValueError(f"cannot fit {k!r}; choose from {', '.join(BOUNDS)}")
    dtype = problem.scene.dtype
    scale = {k: SCALES[k] for k in names}
    u = {k: jnp.asarray(theta0[k] / scale[k], dtype) for k in names}
    vg = value_and_grad(problem)
    opt = optax.adam(learning_rate)
    state = opt.init(u)
    history: list[dict] = []
    best = None
    t_start = time.perf_counter()
    for it in range(iterations + 1):
        theta = {k: u[k] * scale[k] for k in names}
        (loss, flags), g = vg(theta)
        while (new := adapt_scene(problem.scene, flags)) is not None:
            problem = dataclasses.replace(problem, scene=new)
            vg = value_and_grad(problem)
            (loss, flags), g = vg(theta)
        loss = float(loss)
        if not np.isfinite(loss):
            raise FloatingPointError(f"loss is not finite at iteration {it}: theta {theta}")
        rec = {
            "iteration": it,
            "loss": loss,
            **{k: float(v) for k, v in theta.items()},
            **{f"grad_{k}": float(g[k]) for k in names},
        }
        history.append(rec)
        if callback:
            callback(rec)
        if best is None or loss < best["loss"]:
            best = rec
        if it == iterations:
            break
        gu = {k: g[k] * scale[k] for k in names}
        upd, state = opt.update(gu, state, u)
        u = optax.apply_updates(u, upd)
        u = {k: jnp.clip(u[k], BOUNDS[k][0] / scale[k], BOUNDS[k][1] / scale[k]) for k in names}
    return FitResult(
        theta={k: best[k] for k in names},
        loss_initial=history[0]["loss"],
        loss_final=best["loss"],
        history=history,
        seconds=time.perf_counter() - t_start,
    )


def profile(problem: Problem, name: str, values, fixed: dict[str, float] | None = None):
    """Loss and d loss / d name at each value, in one vmapped, compiled call.

    Returns (losses, gradients) as numpy arrays.
    """
    from calibrate.loss import make_loss, run_adapting

    fixed = dict(fixed or {})
    dtype = problem.scene.dtype

    def run(pb):
        loss = make_loss(pb)

        def one(v):
            theta = {**{k: jnp.asarray(x, dtype) for k, x in fixed.items()}, name: v}
            (val, flags), g = jax.value_and_grad(loss, has_aux=True)(theta)
            return (val, g[name]), flags

        return jax.jit(jax.vmap(one))(jnp.asarray(values, dtype))

    (vals, grads), _ = run_adapting(run, problem)
    return np.asarray(vals), np.asarray(grads)
