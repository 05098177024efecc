"""C_S and t0 with their uncertainties, from the curvature of the ensemble NLL.

At the optimum (c, t0) the NLL (calibrate.likelihood) is approximated by a quadratic
whose 2x2 Hessian gives the covariance, cov = H^-1 (the Laplace approximation):

* d2 NLL / dC_S^2: a central difference of step h (about 0.02) of the NLL at fixed t0,
  from three ensemble runs with the same jittered states (common random numbers: the
  difference sees C_S, not a new draw of the members); the NLL is even in C_S
  (nu_t ~ C_S^2), so a step below 0 is reflected;
* d2 NLL / dt0^2: exact on the stored histories (t0 only moves the times at which they
  are read; jax AD through the interpolation);
* d2 NLL / dC_S dt0: the central difference in C_S of the exact d NLL / dt0.

``profile_scan`` checks it: the NLL minimised over t0 on a C_S grid, whose points
NLL - min = 1/2 bound the 1-sigma interval. Where the NLL is quadratic the two agree.

Past the predictability horizon each run of the ensemble is a new draw, so the scanned
NLL scatters about its trend by a few units (measured: about 2 at 2D nx = 10, 8
members), as much as the rise that defines one sigma. ``scan_estimate`` therefore
smooths the scan first: a polynomial least-squares fit to the points within
SMOOTH_CUT of the lowest, and the mean and spread of exp(-NLL) under it over the
fitted range (a flat prior on C_S) the estimate and its uncertainty, with the Laplace
value (the fit's curvature at its minimum) beside it as the check and the Monte-Carlo error of the
estimate from the scan's scatter about the fit.
``horizon`` is the predictability horizon of the members' forward-mode derivatives.

The NLL treats its points as independent, but a realisation whose front runs ahead
stays ahead: the members' deviations from their mean are correlated in time, and
the data carry less information than the NLL's curvature says. ``linearised_spread``
measures how far the fit would move were the data one more realisation, from the
members themselves (each taken in turn as the data, linearised about the fit: the
sandwich covariance of a misspecified likelihood); ``realisation_spread`` evaluates it
at a fit, and the fit widens its sigmas by the ratio. ``joint_spread`` does the same
for one C_S fitted to several experiments, each with its own t0.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from calibrate.likelihood import (
    best_t0,
    chi2_from_histories,
    ensemble_histories,
    member_points,
    nll_from_histories,
)
from calibrate.loss import Adaptive, Problem
from jaxsph.ensemble import replicate

#: Step of the central difference in C_S.
CS_STEP = 0.02
#: [decision] C_S values closer than this are one value. Grids built by np.linspace
#: over different ranges land a last bit apart (0.15 and 0.15000000000000002): as two
#: values they would run the same ensemble twice and count its point twice in the
#: smoothing fit. 1e-9 is far below any step a scan takes and far above the rounding.
CS_TOL = 1e-9


def distinct(values, taken=()) -> np.ndarray:
    """Indices of ``values``, in their order, less each value within CS_TOL of an
    earlier one or of any in ``taken``."""
    v = np.asarray(values, float).ravel()
    seen = [float(x) for x in np.asarray(taken, float).ravel()]
    keep = []
    for i, x in enumerate(v):
        if not any(abs(x - y) <= CS_TOL for y in seen):
            keep.append(i)
            seen.append(float(x))
    return np.asarray(keep, int)


def problem_key(problem: Problem) -> str:
    """16 hex digits that fix the problem's ensemble histories at any one C_S: the
    jaxsph version, the scene (its Config, initial state, walls, parameters other than
    C_S, gauges and meta), the members with their jitter and seed, the observables, the
    front's definition and the run's length. Two problems with one key run the same
    histories at every C_S (history_evaluator's cache)."""
    from jaxsph import __version__

    sc, pb = problem.scene, problem
    h = hashlib.sha256()
    for x in (__version__, sc.config, sc.gauges, sc.meta, pb.members, pb.jitter, pb.seed,
              pb.observables, pb.front, pb.front_count, pb.tau_dx, pb.n_blocks):  # fmt: skip
        h.update(repr(x).encode() + b"\0")
    for leaf in jax.tree_util.tree_leaves((sc.state, sc.walls, sc.params._replace(cs=0.0))):
        a = np.asarray(leaf)
        h.update(repr((a.dtype.str, a.shape)).encode() + a.tobytes())
    return h.hexdigest()[:16]


def _stored(cache: str, key: str) -> dict[float, str]:
    """C_S -> file of the histories that ``cache`` holds for the problem ``key``."""
    out = {}
    for name in os.listdir(cache):
        head, _, tail = name.partition("_")
        if head == key and tail.endswith(".npz"):
            try:
                out[float(tail[:-4])] = os.path.join(cache, name)
            except ValueError:  # not a file of ours
                pass
    return out


def history_evaluator(problem: Problem, log=None, cache: str | None = None):
    """cs -> (t (B+1,), histories (one (M, B+1) array per observable, m)) as numpy: the
    problem's ensemble, compiled once, re-run with a grown neighbour capacity while it
    overflows (loss.Adaptive). The same jittered states at every C_S, so a value asked
    for again (the uncertainty and the realisation spread both read cs and cs +- step)
    is answered from memory, not run again (within CS_TOL: see ``distinct``).

    cache: a folder where each run's histories are written as it finishes
    (KEY_CS.npz, KEY = problem_key) and read back instead of running again, by this
    evaluator or a later one: an interrupted fit resumes where it stopped."""

    def build(pb):
        states = replicate(pb.scene, members=pb.members, jitter=pb.jitter, seed=pb.seed)

        def histories(cs):
            return ensemble_histories(pb, pb.scene.params._replace(cs=cs), states=states)

        return jax.jit(histories)

    run = Adaptive(build, problem, flags=lambda out: out[2], log=log)
    dtype = problem.scene.dtype
    key_, stored = "", {}
    if cache:
        key_ = problem_key(problem)
        os.makedirs(cache, exist_ok=True)
        stored = _stored(cache, key_)

    done = {}

    def compute(cs):
        if cs in stored:
            with np.load(stored[cs]) as z:
                return z["t"], tuple(z[f"h{i}"] for i in range(int(z["n"])))
        t, hist, _ = run(jnp.asarray(cs, dtype))
        t, hist = np.asarray(t), tuple(np.asarray(h) for h in hist)
        if cache:
            path = os.path.join(cache, f"{key_}_{cs!r}.npz")
            with open(path + ".part", "wb") as f:
                np.savez(f, t=t, n=len(hist), **{f"h{i}": h for i, h in enumerate(hist)})
            os.replace(path + ".part", path)
        return t, hist

    def evaluate(cs):
        key = abs(float(cs))  # even in C_S
        key = next((k for k in (*done, *stored) if abs(k - key) <= CS_TOL), key)
        if key not in done:
            done[key] = compute(key)
        return done[key]

    return evaluate


def _t0_derivatives(problem: Problem, t, hist, t0):
    """(NLL, d NLL / dt0, d2 NLL / dt0^2) of the stored histories at t0, by jax AD."""
    t = jnp.asarray(t)
    hist = tuple(jnp.asarray(h) for h in hist)

    def f(s):
        return nll_from_histories(problem, t, hist, s)

    s = jnp.asarray(t0, t.dtype)
    return float(f(s)), float(jax.grad(f)(s)), float(jax.grad(jax.grad(f))(s))


class Uncertainty(NamedTuple):
    """C_S and t0 (s) at the optimum, their standard deviations, their correlation, the
    2x2 Hessian of the NLL in (C_S, t0) and the NLL there. A Hessian that is not
    positive definite (no minimum) gives NaN deviations."""

    cs: float
    t0: float
    cs_std: float
    t0_std: float
    corr: float
    hessian: np.ndarray
    nll: float


def uncertainty(
    problem: Problem,
    cs: float,
    *,
    t0: float | None = None,
    step: float = CS_STEP,
    fit_t0: bool = True,
    evaluate=None,
) -> Uncertainty:
    """The Laplace approximation at (cs, t0) (module docstring); t0 defaults to the best
    one for the histories at cs. ``fit_t0=False``: t0 is known, so sigma_cs =
    1 / sqrt(d2 NLL / dC_S^2) and t0_std = 0. evaluate: cs -> (t, histories)
    (default history_evaluator(problem); three calls)."""
    ev = history_evaluator(problem) if evaluate is None else evaluate
    t, hist = ev(cs)
    if t0 is None:
        t0 = float(best_t0(problem, jnp.asarray(t), tuple(jnp.asarray(h) for h in hist)))
    f0, _, k0 = _t0_derivatives(problem, t, hist, t0)
    fp, gp, _ = _t0_derivatives(problem, *ev(cs + step), t0)
    fm, gm, _ = _t0_derivatives(problem, *ev(abs(cs - step)), t0)
    hcc = (fp - 2.0 * f0 + fm) / step**2
    hct = (gp - gm) / (2.0 * step)
    h = np.array([[hcc, hct], [hct, k0]])
    nan = float("nan")
    if not fit_t0:
        return Uncertainty(cs, t0, 1 / math.sqrt(hcc) if hcc > 0 else nan, 0.0, nan, h, f0)
    if not (hcc > 0 and k0 > 0 and np.linalg.det(h) > 0):
        return Uncertainty(cs, t0, nan, nan, nan, h, f0)
    cov = np.linalg.inv(h)
    sc, st = math.sqrt(cov[0, 0]), math.sqrt(cov[1, 1])
    return Uncertainty(cs, t0, sc, st, float(cov[0, 1] / (sc * st)), h, f0)


def linearised_spread(jac, members, sd):
    """(cov, cov_independent): the covariance of the parameters fitted to one more
    realisation of the flow, linearised about the fit (module docstring), and what the
    NLL's curvature says it is.

    jac (P, K): d mean / d theta at each data point; members (M, P): the members' values
    there; sd (P,): the stated measurement errors. With weights w = 1 / v (v the NLL's
    variance, likelihood module docstring) the fit moves by A^-1 J^T W r for a residual
    r, A = J^T W J. The NLL treats the points as independent, so it takes cov(r) = 1/w
    and says A^-1. A realisation that runs ahead stays ahead, so r is correlated across
    points: its covariance is the members' (1 + 1/M) plus the measurement's, and the fit
    moves by A^-1 B A^-1 with B = J^T W cov(r) W J (the sandwich of a misspecified
    likelihood), taken from the M members one by one as if each were the data."""
    return _sandwich(*linearised_parts(jac, members, sd))


def _sandwich(a, b):
    """(A^-1 B A^-1, A^-1)."""
    a_inv = np.linalg.inv(a)
    return a_inv @ b @ a_inv, a_inv


def linearised_parts(jac, members, sd):
    """(A, B) of linearised_spread, (K, K) each: the NLL's curvature J^T W J and the
    covariance of its score J^T W r under one more realisation. Independent experiments
    add both (joint_spread)."""
    jac, y, sd = np.asarray(jac, float), np.asarray(members, float), np.asarray(sd, float)
    m = y.shape[0]
    d = y - y.mean(0)
    w = 1.0 / ((d**2).sum(0) / (m - 1) * (1.0 + 1.0 / m) + sd**2)
    score = (d * w) @ jac  # (M, K): J^T W d of each member
    b = (1.0 + 1.0 / m) * score.T @ score / (m - 1) + jac.T @ (((w * sd) ** 2)[:, None] * jac)
    return jac.T @ (w[:, None] * jac), b


def joint_spread(parts, birges):
    """(cov, cov_independent) of (C_S, t0_1, ..., t0_K) fitted to K experiments at once,
    as linearised_spread has it for one: parts[k] = (A_k, B_k) of experiment k in its
    (C_S, t0_k) (linearised_parts, realisation_parts), birges[k] the Birge ratio its
    NLL is divided by in the joint profile (fit.joint_scan_fit). Its members are
    independent of the other experiments', so the curvatures A_k / beta_k add, and so
    do the scores' covariances (B_k + (beta_k - 1) A_k) / beta_k^2: the members' share
    and the misfit beyond it ((beta_k - 1) v per point, independent, as the Birge ratio
    models it). With every B_k = A_k the sandwich is the tempered curvature's inverse,
    cov_independent; for K = 1 it is the single fit's widening."""
    k = len(parts)
    a_sum, s_sum = np.zeros((k + 1, k + 1)), np.zeros((k + 1, k + 1))
    for i, ((a, b), beta) in enumerate(zip(parts, birges, strict=True)):
        at = np.ix_([0, i + 1], [0, i + 1])
        a_t, b_t = tempered_parts(a, b, beta)
        a_sum[at] += a_t
        s_sum[at] += b_t
    return _sandwich(a_sum, s_sum)


def tempered_parts(a, b, birge: float):
    """(A, B) of linearised_parts for an NLL divided by its Birge ratio ``birge``
    (scan_estimate's temper): the curvature A / birge, and the score's covariance
    (B + (birge - 1) A) / birge^2, the members' share and the misfit beyond it."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return a / birge, (b + (birge - 1.0) * a) / birge**2


def widening_factors(cov, cov_independent) -> np.ndarray:
    """How far to widen each sigma the NLL's independent points give: the sandwich's
    standard deviation over theirs, never below 1. NaN where either is not finite."""
    ratio = np.sqrt(np.diag(cov) / np.diag(cov_independent))
    return np.where(np.isfinite(ratio), np.maximum(1.0, ratio), np.nan)


class Spread(NamedTuple):
    """How far one more realisation moves the fit (linearised_spread): the standard
    deviations of C_S and t0 (s) and their correlation, each deviation over the one
    the NLL's independent points imply (1 where the points are independent), and the
    factor each sigma of a fit tempered by its Birge ratio is widened by
    (widening_factors of tempered_parts, as joint_spread has it for one experiment:
    above a Birge ratio the sigmas already carry the misfit, and only the members'
    share is widened). The t0 fields are NaN where t0 is not fitted."""

    cs_std: float
    t0_std: float
    corr: float
    cs_factor: float
    t0_factor: float
    cs_widening: float = 1.0
    t0_widening: float = float("nan")


def realisation_spread(problem: Problem, cs: float, t0: float, *, fit_t0: bool = True,
                       birge: float = 1.0, **kw) -> Spread:  # fmt: skip
    """linearised_spread at (cs, t0), with realisation_parts's keywords (step,
    evaluate), and the widening of a fit whose NLL is divided by ``birge``; three
    ensemble runs."""
    a, b = realisation_parts(problem, cs, t0, fit_t0=fit_t0, **kw)
    cov, ind = _sandwich(a, b)
    wide = widening_factors(*_sandwich(*tempered_parts(a, b, birge)))
    sd_, ind_sd = np.sqrt(np.diag(cov)), np.sqrt(np.diag(ind))
    nan = float("nan")
    if not fit_t0:
        return Spread(float(sd_[0]), nan, nan, float(sd_[0] / ind_sd[0]), nan, float(wide[0]))
    return Spread(float(sd_[0]), float(sd_[1]), float(cov[0, 1] / (sd_[0] * sd_[1])),
                  float(sd_[0] / ind_sd[0]), float(sd_[1] / ind_sd[1]), float(wide[0]),
                  float(wide[1]))  # fmt: skip


def realisation_parts(
    problem: Problem,
    cs: float,
    t0: float,
    *,
    step: float = CS_STEP,
    fit_t0: bool = True,
    evaluate=None,
):
    """linearised_parts at (cs, t0), in (C_S, t0) or (C_S,) without ``fit_t0``: d mean /
    dC_S by the central difference of step ``step`` (common random numbers, as
    uncertainty), d mean / dt0 exact on the stored histories; three ensemble runs."""
    ev = history_evaluator(problem) if evaluate is None else evaluate

    def points(c):
        t, hist = ev(c)
        t, hist = jnp.asarray(t), tuple(jnp.asarray(h) for h in hist)
        return lambda s: member_points(problem, t, hist, s)

    at = points(cs)
    s0 = jnp.asarray(t0, problem.scene.dtype)
    y, _, sd = at(s0)
    cols = [(points(cs + step)(s0)[0].mean(0) - points(abs(cs - step))(s0)[0].mean(0))
            / (2.0 * step)]  # fmt: skip
    if fit_t0:
        cols.append(jax.jacfwd(lambda s: at(s)[0].mean(0))(s0))
    return linearised_parts(np.stack([np.asarray(c) for c in cols], 1), y, sd)


class ProfileScan(NamedTuple):
    """The profile likelihood: C_S values, min over t0 of the NLL, the t0 used (s),
    d2 NLL / dt0^2 there (1/s^2, exact on the stored histories), the misfit chi^2
    there (likelihood.chi2_from_histories; None or NaN where not taken) and the number
    of data points."""

    cs: np.ndarray
    nll: np.ndarray
    t0: np.ndarray
    t0_curvature: np.ndarray | None = None
    chi2: np.ndarray | None = None
    points: int = 0

    def merged(self, other: ProfileScan) -> ProfileScan:
        """Both scans' points, sorted by C_S; a value in both (within CS_TOL) keeps
        this scan's point only."""
        cs = np.concatenate([self.cs, other.cs])
        first = distinct(cs)
        first = first[np.argsort(cs[first], kind="stable")]

        def col(x, n):
            return np.full(n, np.nan) if x is None else np.asarray(x, float)

        parts = [np.concatenate([col(a, len(self.cs)), col(b, len(other.cs))])[first]
                 for a, b in zip(self[:5], other[:5], strict=True)]  # fmt: skip
        return ProfileScan(*parts, points=self.points or other.points)


def profile_scan(problem: Problem, cs_values, *, evaluate=None, callback=None) -> ProfileScan:
    """NLL minimised over t0 (likelihood.best_t0, on the stored histories) at each C_S;
    one ensemble run per value, compiled once. callback(cs, nll, t0) after each."""
    ev = history_evaluator(problem) if evaluate is None else evaluate
    nll, t0s, curv, chi2, n = [], [], [], [], 0
    for c in cs_values:
        t, hist = ev(c)
        t, hist = jnp.asarray(t), tuple(jnp.asarray(h) for h in hist)
        s = best_t0(problem, t, hist) if problem.profile_t0 else jnp.zeros((), t.dtype)
        f, _, k = _t0_derivatives(problem, t, hist, float(s))
        x2, n = chi2_from_histories(problem, t, hist, s)
        nll.append(f)
        t0s.append(float(s))
        curv.append(k)
        chi2.append(x2)
        if callback:
            callback(float(c), f, float(s))
    return ProfileScan(np.asarray(cs_values, float), np.asarray(nll), np.asarray(t0s),
                       np.asarray(curv), np.asarray(chi2), n)  # fmt: skip


def birge_ratio(scan: ProfileScan, *, fitted: int = 2) -> float:
    """chi^2 / (points - fitted) at the scan's lowest NLL, at least 1: how far the
    model misses the data beyond the members' scatter and the stated errors. 1 where
    the chi^2 is not known."""
    if scan.chi2 is None or scan.points <= fitted:
        return 1.0
    x2 = float(np.asarray(scan.chi2)[int(np.argmin(scan.nll))])
    return max(1.0, x2 / (scan.points - fitted)) if math.isfinite(x2) else 1.0


def profile_interval(scan: ProfileScan, level: float = 0.5) -> tuple[float, float]:
    """(lo, hi): where the profile NLL first rises ``level`` above its minimum on each
    side of the lowest grid point, linearly interpolated; NaN on a side it never does
    within the grid. level 1/2 gives the 1-sigma interval."""
    c, f = scan.cs, scan.nll - np.min(scan.nll)
    j = int(np.argmin(f))

    def cross(idx):
        for a, b in zip(idx[:-1], idx[1:], strict=True):
            if f[b] >= level:
                return float(c[a] + (level - f[a]) * (c[b] - c[a]) / (f[b] - f[a]))
        return float("nan")

    return cross(list(range(j, -1, -1))), cross(list(range(j, len(c))))


def member_derivatives(problem: Problem, cs: float, *, log=None):
    """(t (B+1,), front (M, B+1) m, d front / d C_S (M, B+1) m) of every member: one
    forward-mode JVP through the vmapped ensemble, the tangent shared by the members."""
    dtype = problem.scene.dtype
    problem = dataclasses.replace(problem, observables=("front",))

    def build(pb):
        states = replicate(pb.scene, members=pb.members, jitter=pb.jitter, seed=pb.seed)

        def f(c):
            t, hist, flags = ensemble_histories(pb, pb.scene.params._replace(cs=c), states=states)
            return hist[0], (t, flags)

        def run(c):
            x, dx, (t, flags) = jax.jvp(f, (c,), (jnp.ones_like(c),), has_aux=True)
            return t, x, dx, flags

        return jax.jit(run)

    run = Adaptive(build, problem, flags=lambda out: out[3], log=log)
    t, x, dx, _ = run(jnp.asarray(cs, dtype))
    return np.asarray(t), np.asarray(x), np.asarray(dx)


#: Width (s) of the window in which horizon takes the majority: about one doubling
#: time of the members' scatter (15-20 ms at 2D nx = 10-20), so one brief return of
#: the sd below the mean's size does not move the horizon, and a lasting one does.
HORIZON_WINDOW = 0.02


def horizon(t, derivatives, *, window: float = HORIZON_WINDOW) -> float | None:
    """The predictability horizon (s): the earliest time after which the members'
    derivatives (M, B+1) scatter more than their mean, sd > |mean| at most times of
    the ``window`` (s) centred on every later time (clipped at the ends; window = 0:
    at every later time). None with fewer than two members or where that does not
    hold at the end."""
    d = np.asarray(derivatives)
    if d.shape[0] < 2:
        return None
    t = np.asarray(t)
    mean, sd = d.mean(0), d.std(0, ddof=1)
    bad = sd > np.abs(mean)
    if window > 0:
        counts = np.concatenate([[0], np.cumsum(bad)])
        lo = np.searchsorted(t, t - 0.5 * window, "left")
        hi = np.searchsorted(t, t + 0.5 * window, "right")
        bad = 2 * (counts[hi] - counts[lo]) > hi - lo
    if not bad[-1]:
        return None
    k = len(bad) - 1
    while k > 0 and bad[k - 1]:
        k -= 1
    return float(t[k])


#: Scan points within this NLL of the lowest enter scan_estimate's smoothing fit
#: (exp(-20) ~ 2e-9: the profile likelihood beyond it carries no weight).
SMOOTH_CUT = 20.0
#: Parametric-bootstrap draws for the Monte-Carlo error of the scan's estimate.
BOOTSTRAP = 400


class ScanEstimate(NamedTuple):
    """C_S and t0 from a smoothed profile-likelihood scan (scan_estimate).

    cs and cs_std: the mean and standard deviation of the smoothed profile likelihood
    exp(-NLL) in C_S over the fitted range (a flat prior); cs_laplace: 1 / sqrt of the
    smoothed NLL's curvature at its minimum (equal to cs_std where the NLL is
    quadratic); cs_mc: the Monte-Carlo error of cs from the scan's scatter about the
    fit (a new seed of the members moves cs by about this). t0 (s): the profiled t0 at
    cs (a quadratic fit of the scan's t0); t0_std: sqrt(E[1 / (d2 NLL / dt0^2)] +
    Var(t0(C_S))) under the same weights; corr: their correlation. degree: of the
    polynomial; residual_sd: the scan's scatter about it (NLL units); used: the fitted
    points (mask over the scan); at_edge: the smoothed minimum is on the edge of the
    fitted points, so it may lie beyond the scan. birge: the Birge ratio the NLL was
    divided by (birge_ratio; 1 where the model fits within its errors). t0_mc: the
    Monte-Carlo error of t0, cs_mc carried along the profiled t0 (where C_S and t0
    correlate, a new seed moves both)."""

    cs: float
    cs_std: float
    cs_laplace: float
    cs_mc: float
    t0: float
    t0_std: float
    corr: float
    degree: int
    residual_sd: float
    used: np.ndarray
    at_edge: bool
    birge: float = 1.0
    t0_mc: float = 0.0


#: NLL rise (above the fitted points' lowest) at which scan_estimate's fit weighs a
#: point half as much as the lowest: the bottom carries the likelihood, the walls only
#: bound it.
BOTTOM = 2.0


def _smooth(c, f, degree):
    """Weighted least-squares polynomial of f in C_S (weights 1 / (1 + rise / BOTTOM),
    in the scaled variable)."""
    mid, half = 0.5 * (c.max() + c.min()), max(0.5 * (c.max() - c.min()), 1e-12)
    w = 1.0 / (1.0 + (f - f.min()) / BOTTOM)
    return np.polynomial.Polynomial.fit(c, f, degree, w=w, domain=[mid - half, mid + half])


def _moments(g, fg):
    """Weights of exp(-(fg - min)) on the uniform grid g, normalised; mean and sd."""
    w = np.exp(-(fg - fg.min()))
    w /= w.sum()
    mu = float(np.sum(w * g))
    return w, mu, float(np.sqrt(np.sum(w * (g - mu) ** 2)))


def smoothed_profile(scan: ProfileScan, estimate: ScanEstimate):
    """(C_S grid, smoothed NLL / birge) over the points an estimate used, for plotting."""
    used = estimate.used
    c, f = np.asarray(scan.cs, float)[used], np.asarray(scan.nll, float)[used] / estimate.birge
    g = np.linspace(c.min(), c.max(), 201)
    return g, _smooth(c, f, estimate.degree)(g)


def scan_estimate(
    scan: ProfileScan, *, cut: float = SMOOTH_CUT, seed: int = 0, temper: bool = True
) -> ScanEstimate:
    """C_S +- sigma and t0 +- sigma from a profile scan (module docstring).

    The points with NLL - min <= cut (at least the five nearest the lowest) get a
    least-squares polynomial weighted towards the bottom (BOTTOM), of degree 4 from 9
    points and 2 below: the profile's
    bottom can be flatter than a parabola, and a quartic needs the points to tell.
    cs is the mean of exp(-NLL) under it, which stays put where the bottom is flat and
    the minimum would wander with the noise. t0 and its spread come from a quadratic
    fit of the scan's profiled t0 and the exact t0 curvature at each point, weighted
    like C_S.

    temper: where the misfit chi^2 at the lowest point exceeds its degrees of freedom
    (birge_ratio B > 1: the model misses the data by more than the members' scatter
    and the stated errors allow), the NLL and the t0 curvature are divided by B before
    all of the above, which widens every sigma by sqrt(B) (the Birge scale factor: the
    errors are taken as sqrt(B) times larger, the misfit as model error)."""
    b = birge_ratio(scan) if temper else 1.0
    c, f = np.asarray(scan.cs, float), np.asarray(scan.nll, float) / b
    order = np.argsort(c)
    c, f, t0 = c[order], f[order], np.asarray(scan.t0, float)[order]
    kt = scan.t0_curvature
    kt = np.full(len(c), np.nan) if kt is None else np.asarray(kt, float)[order] / b
    used = f - f.min() <= cut
    if used.sum() < 5:
        j = int(np.argmin(f))
        near = np.argsort(np.abs(np.arange(len(c)) - j), kind="stable")[: min(5, len(c))]
        used = np.zeros(len(c), bool)
        used[near] = True
    cu, fu = c[used], f[used]
    degree = 4 if len(cu) >= 9 else 2
    if len(cu) < degree + 1:
        raise ValueError(f"scan_estimate needs at least 3 scan points, got {len(cu)}")
    poly = _smooth(cu, fu, degree)
    resid = fu - poly(cu)
    dof = len(cu) - degree - 1
    rsd = float(np.sqrt(np.sum(resid**2) / dof)) if dof > 0 else 0.0
    g = np.linspace(cu.min(), cu.max(), 2001)
    fg = poly(g)
    k = int(np.argmin(fg))
    curv = float(poly.deriv(2)(g[k]))
    lap = 1.0 / math.sqrt(curv) if curv > 0 else float("nan")
    w, cs, sd = _moments(g, fg)
    rng = np.random.default_rng(seed)
    draws = [_moments(g, _smooth(cu, fu + rsd * rng.standard_normal(len(cu)), degree)(g))[1]
             for _ in range(BOOTSTRAP if rsd > 0 else 0)]  # fmt: skip
    mc = float(np.std(draws, ddof=1)) if len(draws) > 1 else 0.0
    tfit = np.polynomial.Polynomial.fit(cu, t0[used], min(2, len(cu) - 1))
    tg = np.clip(tfit(g), t0[used].min(), t0[used].max())
    # A new seed moves C_S along the profile's ridge, and t0 with it.
    t_draws = np.interp(draws, g, tg)
    t_mc = float(np.std(t_draws, ddof=1)) if len(draws) > 1 else 0.0
    kg = np.interp(g, cu, kt[used])
    t_mu = float(np.sum(w * tg))
    cond = np.where(kg > 0, 1.0 / np.where(kg > 0, kg, 1.0), np.nan)
    t_var = float(np.sum(w * (cond + (tg - t_mu) ** 2)))
    t_sd = math.sqrt(t_var) if math.isfinite(t_var) else float("nan")
    cov = float(np.sum(w * (g - cs) * (tg - t_mu)))
    corr = cov / (sd * t_sd) if sd > 0 and t_sd > 0 else float("nan")
    edge = k in (0, len(g) - 1)
    t_cs = float(np.interp(cs, g, tg))
    return ScanEstimate(cs, sd, lap, mc, t_cs, t_sd, corr, degree, rsd,
                        used[np.argsort(order)], edge, b, t_mc)  # fmt: skip
