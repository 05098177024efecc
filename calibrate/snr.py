"""Signal-to-noise ratio of estimators of d NLL / d C_S across independent ensembles.

Each seed draws a new ensemble (its members' jitter); an estimator's value scatters
between seeds. Its SNR is the mean over K seeds divided by its standard error,
mean / (sd / sqrt(K)). Estimators, all of the ensemble NLL with t0 profiled
(calibrate.likelihood):

* ``ad``: forward-mode AD (one JVP through the vmapped ensemble) over the whole window;
* ``ad-window``: the same with the data cut at ``t_max`` (s), e.g. the horizon;
* ``central``: (NLL(C_S + sqrt(3) S) - NLL(C_S - sqrt(3) S)) / (2 sqrt(3) S), forward
  runs only. This is exactly the derivative of the Gaussian-smoothed NLL (width S)
  from 3 Gauss-Hermite nodes (fit.smoothed_from_values: the middle node has weight
  0 in the derivative), so it is named as what it is.

Run ``python -m calibrate.snr --help``.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from calibrate.likelihood import best_t0, ensemble_histories, nll_from_histories
from calibrate.loss import Problem
from jaxsph.ensemble import any_flags, replicate

ESTIMATORS = ("ad", "ad-window", "central")


def _profiled_nll(problem: Problem):
    """jit((cs, states) -> (NLL with t0 profiled, its forward-mode d/dC_S, flags))."""

    def f(cs, states):
        t, hist, flags = ensemble_histories(problem, problem.scene.params._replace(cs=cs),
                                            states=states)  # fmt: skip
        t0 = best_t0(problem, t, hist)  # envelope theorem: no gradient through t0
        return nll_from_histories(problem, t, hist, t0), flags

    def g(cs, states):
        val, dval, flags = jax.jvp(lambda c: f(c, states), (cs,), (jnp.ones_like(cs),),
                                   has_aux=True)  # fmt: skip
        return val, dval, any_flags(flags)

    return jax.jit(g), jax.jit(lambda cs, states: f(cs, states)[0])


def gradient_estimates(
    problem: Problem,
    cs: float,
    *,
    seeds,
    estimator: str,
    t_max: float | None = None,
    smooth: float = 0.02,
) -> tuple[np.ndarray, float]:
    """(one estimate of d NLL / d C_S per seed, seconds per estimate after compiling).
    problem: a likelihood Problem (members, jitter; its seed is replaced)."""
    if estimator not in ESTIMATORS:
        raise ValueError(f"unknown estimator {estimator!r}; choose from {', '.join(ESTIMATORS)}")
    pb = dataclasses.replace(problem, profile_t0=True)
    if estimator == "ad-window":
        if t_max is None:
            raise ValueError("ad-window needs t_max (s)")
        pb = dataclasses.replace(pb, data=pb.data.window(t_max=t_max))
    grad_fn, value_fn = _profiled_nll(pb)
    dtype = pb.scene.dtype
    c = jnp.asarray(cs, dtype)
    out, seconds = [], []
    for i, seed in enumerate(seeds):
        states = replicate(pb.scene, members=pb.members, jitter=pb.jitter, seed=int(seed))
        start = time.perf_counter()
        if estimator == "central":
            h = math.sqrt(3.0) * smooth
            up = float(value_fn(jnp.asarray(cs + h, dtype), states))
            down = float(value_fn(jnp.asarray(abs(cs - h), dtype), states))
            out.append((up - down) / (2 * h))
        else:
            _, d, flags = grad_fn(c, states)
            if int(flags):
                raise RuntimeError(f"neighbour-table overflow {int(flags)}; raise capacities")
            out.append(float(d))
        if i:  # the first call compiles
            seconds.append(time.perf_counter() - start)
    return np.asarray(out), float(np.mean(seconds)) if seconds else float("nan")


def snr(estimates) -> float:
    """mean / standard error of the mean over the seeds."""
    e = np.asarray(estimates, float)
    return float(np.mean(e) / (np.std(e, ddof=1) / math.sqrt(len(e))))


def main(argv=None) -> int:
    from calibrate.cli import _observables
    from calibrate.data import NAMES, load
    from jaxsph.cli import UsageError, _count, _nonneg, _Parser, _positive
    from jaxsph.scenes import dam_break

    p = _Parser(prog="python -m calibrate.snr", description=__doc__.split("\n")[0])
    p.add_argument("--data", default="koshizuka-oka-1996", choices=NAMES, help="the dataset")
    p.add_argument("--observables", default="front", help="a comma list from front, height")
    p.add_argument("--nx", type=_count("--nx", minimum=2), default=10,
                   help="particles across the column")  # fmt: skip
    p.add_argument("--dt", type=_positive("--dt"), default=None,
                   help="time step (s; default: the scene's)")  # fmt: skip
    p.add_argument("--cs", type=_nonneg("--cs"), default=0.13, help="where to differentiate")
    p.add_argument("--members", type=_count("--members", minimum=1), default=8,
                   help="members of each ensemble")  # fmt: skip
    p.add_argument("--jitter", type=_nonneg("--jitter"), default=0.05,
                   help="the members' initial displacement (dx)")  # fmt: skip
    p.add_argument("--seeds", type=_count("--seeds", minimum=2), default=8,
                   help="independent ensembles")  # fmt: skip
    p.add_argument("--estimators", default=",".join(ESTIMATORS),
                   help="a comma list from " + ", ".join(ESTIMATORS))  # fmt: skip
    p.add_argument("--t-max", type=_positive("--t-max"), default=None,
                   help="the data window of ad-window (s; ad-window needs it)")  # fmt: skip
    p.add_argument("--smooth", type=_positive("--smooth"), default=0.02,
                   help="S of the central estimator")  # fmt: skip
    try:
        a = p.parse_args(argv)
    except UsageError as e:
        print(f"calibrate.snr: error: {e}", file=sys.stderr)
        return 2
    if argv is None:  # the command line: the members split over the cores
        from jaxsph.cli import use_every_core

        use_every_core()
    jax.config.update("jax_enable_x64", True)
    est = [e.strip() for e in a.estimators.split(",") if e.strip()]
    bad = [e for e in est if e not in ESTIMATORS]
    if bad:
        print(f"calibrate.snr: error: --estimators: not among {ESTIMATORS}: {bad}", file=sys.stderr)
        return 2
    if "ad-window" in est and a.t_max is None:
        print("calibrate.snr: error: ad-window needs --t-max", file=sys.stderr)
        return 2
    d = load(a.data)
    try:
        obs = _observables(a, d)
    except UsageError as e:
        print(f"calibrate.snr: error: {e}", file=sys.stderr)
        return 2
    sc = dam_break(nx=a.nx, dt=a.dt, precision="float64", column_width=d.L)
    pb = Problem(scene=sc, data=d, likelihood=True, observables=obs, members=a.members,
                 jitter=a.jitter)  # fmt: skip
    print(f"d NLL / d C_S at C_S = {a.cs}: {a.data}, nx {a.nx}, {a.members} members, "
          f"jitter {a.jitter} dx, {a.seeds} seeds")  # fmt: skip
    print(f"{'estimator':>10s} {'mean':>12s} {'sd':>12s} {'SNR':>8s} {'s/estimate':>11s}")
    for e in est:
        vals, secs = gradient_estimates(pb, a.cs, seeds=range(1, a.seeds + 1), estimator=e,
                                        t_max=a.t_max, smooth=a.smooth)  # fmt: skip
        print(f"{e:>10s} {vals.mean():+12.4e} {vals.std(ddof=1):12.4e} {snr(vals):8.2f} "
              f"{secs:11.2f}", flush=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
