"""The ensemble likelihood of the data given (C_S, t0).

The model is an ensemble of M realisations (jaxsph.ensemble.replicate: the scene's
lattice jittered by ``problem.jitter`` dx, seed ``problem.seed``), run as one vmapped
rollout. For each observed series s of the experiment (front Z = x / L, height
H = h / (n^2 L), or a gauge of the scene in its own unit: Pa or m) and each of its
points i at time t_i, the members' histories are read
at t_i - t0 (t0: the gate delay, shared by the experiment's series), giving the
ensemble mean mu_si and unbiased variance var_si. The negative log-likelihood is

    NLL = sum_s sum_i [ (mu_si - y_si)^2 / v_si + log(2 pi v_si) ] / 2,
    v_si = var_si (1 + 1/M) + sd_si^2,

sd_si the series' stated measurement error (jaxsph.experiments): the experiment is one
more realisation of the flow, so its distance from the members' mean has the members'
scatter, plus that of a mean taken over M of them (the 1/M), plus the measurement
error. With one member var = 0 and the NLL is a weighted least squares. For the
front and the height sd_si also holds, in quadrature, the model's resolution error
(problem.resolution_error dx, in the series' units): the members are particle flows
whose front and height are quantised to the spacing dx, and the experiment is not.

The 1 / var_si of M members is itself noisy, and on average too large by
(M - 1) / (M - 3) (1.40 at M = 8, 1.15 at M = 16) where var_si dominates sd_si^2; that
sharpens the NLL, so the uncertainties of a fit are more trustworthy at M >= 16.

The sum treats the points as independent, which the members' deviations are not (a
realisation that runs ahead stays ahead); uncertainty.realisation_spread measures by
how much that understates the fit's uncertainty, and the fit widens its sigmas by it.

t0 can be profiled: for every C_S the best t0 is found on the stored
histories (loss.minimise_t0, no extra simulation); by the envelope theorem the
derivative of the profiled NLL in C_S is the partial one at that t0, which forward
(one JVP through the vmapped ensemble) and reverse mode both give.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from calibrate.front import Observer
from calibrate.loss import CS2_FLOOR, Problem, minimise_t0
from jaxsph.ensemble import any_flags, ensemble_rollout, mean_var, replicate
from jaxsph.experiments import SERIES


def gauges_observed(problem: Problem) -> tuple:
    """The scene's gauges that problem.observables names, in that order; ValueError for
    a name that is neither front, height nor a gauge of the scene."""
    if set(problem.observables) <= set(SERIES):
        return ()
    by_name = {g.name: g for g in problem.scene.gauges}
    out = []
    for k in problem.observables:
        if k in SERIES:
            continue
        if k not in by_name:
            known = ", ".join(SERIES + tuple(by_name))
            raise ValueError(f"unknown observable {k!r}: not {known} (the scene's gauges)")
        out.append(by_name[k])
    return tuple(out)


def observer(problem: Problem) -> Observer:
    return Observer(front=problem.front, tau_dx=problem.tau_dx, count=problem.front_count,
                    height="height" in problem.observables,
                    gauges=gauges_observed(problem))  # fmt: skip


def series(problem: Problem):
    """The windowed data series, in the order of problem.observables; a ValueError for
    one the dataset lacks or whose measurement error it does not state."""
    gauges_observed(problem)
    out = problem.window.series(problem.observables)
    for s in out:
        if s.sd is None:
            raise ValueError(
                f"dataset {problem.data.name} states no measurement error for its {s.label} "
                "(add '# value_error_sd = ...' and/or '# time_error_sd = ...' to its header)"
            )
    return out


def ensemble_histories(problem: Problem, params, *, states=None):
    """(t (B+1,) s, histories, flags (M,)) of the problem's ensemble at ``params``.

    histories: one (M, B+1) array (m, or a gauge's unit) per entry of
    problem.observables, after every
    neighbour-list block, the initial state first. states: the batched initial State
    (default: replicate with the problem's members, jitter and seed).
    """
    sc = problem.scene
    c = sc.config
    if states is None:
        states = replicate(sc, members=problem.members, jitter=problem.jitter,
                           seed=problem.seed)  # fmt: skip
    observe = observer(problem)
    obs, flags = ensemble_rollout(c, params, states, sc.walls, n_blocks=problem.n_blocks,
                                  observe=observe)  # fmt: skip
    by_name = dict(zip(observe.names, obs, strict=True))
    hist = tuple(by_name[k] for k in problem.observables)
    t = c.dt * c.rebuild_every * jnp.arange(problem.n_blocks + 1, dtype=hist[0].dtype)
    return t, hist, flags


def member_points(problem: Problem, t, hist, t0):
    """(members' values (M, P), data y (P,), errors sd (P,)) at every point of every
    observed series in turn, the histories read at t_i - t0 in the series' units. sd:
    the stated measurement error, and for the front and the height the model's
    resolution error (problem.resolution_error dx) in quadrature. Differentiable in
    hist and t0."""
    vals, ys, sds = [], [], []
    for s, h in zip(series(problem), hist, strict=True):
        ts = jnp.asarray(s.t, h.dtype) - t0
        vals.append(jax.vmap(jnp.interp, (None, None, 0))(ts, t, h) / s.scale)
        ys.append(jnp.asarray(s.y, h.dtype))
        sd = jnp.broadcast_to(jnp.asarray(s.sd, h.dtype), ts.shape)
        if s.kind in ("front", "height") and problem.resolution_error:
            res = problem.resolution_error * problem.scene.config.dx / s.scale
            sd = jnp.sqrt(sd**2 + res**2)
        sds.append(sd)
    return jnp.concatenate(vals, 1), jnp.concatenate(ys), jnp.concatenate(sds)


def _residuals(problem: Problem, t, hist, t0):
    """(mu - y, v) at every point: the members' mean less the data at t_i - t0, and the
    variance v = var (1 + 1/M) + sd^2 (module docstring)."""
    y, data, sd = member_points(problem, t, hist, t0)
    mu, var = mean_var(y, 0)
    return mu - data, var * (1.0 + 1.0 / y.shape[0]) + sd**2


def nll_from_histories(problem: Problem, t, hist, t0):
    """The NLL (module docstring) of the stored histories (t (B+1,), one (M, B+1) array
    in m per observable) with gate delay t0 (s). Differentiable in hist and t0."""
    r, v = _residuals(problem, t, hist, t0)
    return 0.5 * jnp.sum(r**2 / v + jnp.log(2.0 * math.pi * v))


def chi2_from_histories(problem: Problem, t, hist, t0):
    """(sum over every point of (mu - y)^2 / v, the number of points): the NLL's
    misfit term alone. Where the model is right it is about the number of points less
    the fitted parameters; far more says the model misses the data by more than the
    members' scatter and the stated errors (uncertainty.birge_ratio)."""
    r, v = _residuals(problem, t, hist, t0)
    return float(jnp.sum(r**2 / v)), int(r.shape[0])


def best_t0(problem: Problem, t, hist):
    """The t0 in problem.t0_range (s) that minimises the NLL of the stored histories."""
    t, hist = jax.lax.stop_gradient(t), jax.lax.stop_gradient(hist)
    return minimise_t0(problem, lambda s: nll_from_histories(problem, t, hist, s), hist[0].dtype)


def params_of(problem: Problem, theta):
    """The scene's Params with theta's Params fields (cs, eps, ...; cs2 = C_S^2) set."""
    upd = {k: v for k, v in theta.items() if k not in ("t0", "cs2")}
    if "cs2" in theta:
        upd["cs"] = jnp.sqrt(theta["cs2"] + CS2_FLOOR)
    return problem.scene.params._replace(**upd)


def make_nll(problem: Problem):
    """nll(theta) -> (NLL, aux), the counterpart of loss.make_loss: theta a dict of
    scalars (cs or cs2, eps, ..., t0); t0 is the best one for the histories when
    problem.profile_t0, else theta's (default 0). aux = {"flags": OR of the members'
    overflow bits, "t0": the t0 used}. The members' initial states are drawn once."""
    series(problem)  # fail early on a missing series or error
    states = replicate(problem.scene, members=problem.members, jitter=problem.jitter,
                       seed=problem.seed)  # fmt: skip

    def nll(theta):
        t, hist, flags = ensemble_histories(problem, params_of(problem, theta), states=states)
        if problem.profile_t0:
            t0 = best_t0(problem, t, hist)
        else:
            t0 = theta.get("t0", jnp.zeros((), hist[0].dtype))
        flags = any_flags(flags) if flags.ndim else flags
        return nll_from_histories(problem, t, hist, t0), {"flags": flags, "t0": t0}

    return nll
