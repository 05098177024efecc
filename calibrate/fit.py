"""Gradient-based fitting of C_S (and eps, t0) with optax, within physical bounds."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from calibrate.loss import AD_MODES, BOUNDS, FIT_NAMES, Adaptive, Problem, value_and_grad

#: Typical size of each optimised variable: the optimiser works in units of these.
SCALES = {"cs": 0.05, "eps": 0.1, "t0": 0.02}


@dataclasses.dataclass
class FitResult:
    theta: dict[str, float]
    loss_initial: float
    loss_final: float
    history: list[dict]
    seconds: float


def at_bounds(theta: dict, rtol: float = 1e-6, bounds=None) -> dict[str, str]:
    """The parameters of ``theta`` that sit on a bound of ``bounds`` (default BOUNDS):
    name -> 'lower'/'upper'.

    A fit that ends there has not found a minimum inside the physical range: the loss
    is lowest at or past the edge, and the number is the bound, not a calibration."""
    bounds = BOUNDS if bounds is None else bounds
    out = {}
    for k, v in theta.items():
        lo, hi = bounds[k]
        tol = rtol * max(hi - lo, 1e-12)
        if v <= lo + tol:
            out[k] = "lower"
        elif v >= hi - tol:
            out[k] = "upper"
    return out


def smoothing_nodes(nodes: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Hermite nodes and weights (summing to 1) for a standard normal variable:
    sum_i w_i f(xi_i) approximates E[f(xi)], xi ~ N(0, 1), exactly for polynomials of
    degree < 2 * nodes."""
    xi, w = np.polynomial.hermite_e.hermegauss(nodes)
    return xi, w / w.sum()


def smoothed_from_values(values, xi, wts, smooth: float) -> tuple[float, float]:
    """(smoothed loss, its derivative) from the losses at C_S + smooth * xi_i.

    With L_s(c) = E[L(c + smooth xi)], Stein's identity gives
    L_s'(c) = E[L(c + smooth xi) xi] / smooth: a derivative from loss values alone,
    whose error is set by the loss's roughness over the smoothing width, not by the
    slope of its fine-scale wiggles (which dominates the reverse-mode average).

    The nodes are symmetric, so the sum pairs each node with its mirror image: at
    C_S = 0, where the reflected evaluations are equal, the derivative is exactly 0
    (not rounding noise, whose sign a sign step would follow off the bound)."""
    v = np.asarray(values, float)
    xi, wts = np.asarray(xi, float), np.asarray(wts, float)
    if not (np.allclose(xi, -xi[::-1]) and np.allclose(wts, wts[::-1])):
        raise ValueError("smoothing nodes must be symmetric about 0")
    return float(np.dot(wts, v)), float(np.dot(wts * xi, v - v[::-1])) / (2 * smooth)


ESTIMATORS = ("ad", "values")


def fit(
    problem: Problem,
    theta0: dict[str, float],
    *,
    iterations: int = 20,
    learning_rate: float = 0.3,
    decay: float = 0.1,
    profile_t0: bool = True,
    smooth: float = 0.0,
    nodes: int = 1,
    estimator: str = "ad",
    ad_mode: str = "reverse",
    callback: Callable[[dict], None] | None = None,
) -> FitResult:
    """Adam (sign steps for the values estimator) on theta / SCALES, projected into
    BOUNDS after every step.

    The step size follows a cosine from ``learning_rate`` down to ``decay`` times it
    at the last iteration (``decay`` = 1: a fixed rate). On the rough C_S landscape a
    fixed rate keeps Adam walking once it is in the basin; the decay makes it settle.

    theta0: starting values of the fitted names (cs, eps, t0). With ``profile_t0`` a
    fitted t0 is not a gradient variable: every evaluation uses the best t0 for its
    front history (loss.best_shift), so the optimiser walks in C_S (and eps) only.

    With ``smooth`` > 0 the optimiser minimises the Gaussian-smoothed loss
    E[L(C_S + smooth * xi)], xi ~ N(0, 1), and follows its gradient, estimated as the
    Gauss-Hermite average of ``nodes`` reverse-mode gradients (an ensemble of runs
    at nodes around C_S; C_S < 0 is reflected, the loss being even in C_S). This
    averages out the fine-scale roughness of the loss in C_S, which otherwise sends
    the local gradient in either direction (see the profile notebook).

    ad_mode: how the "ad" estimator differentiates (loss.value_and_grad): "reverse"
    (jax.grad through the rematerialised rollout) or "forward" (one JVP per gradient
    variable; the same derivatives, about half the time of reverse mode for C_S alone).

    estimator "values" estimates the smoothed loss's derivative in C_S from the
    members' losses instead (smoothed_from_values): forward runs only, in one vmapped
    call, about a quarter of the cost of the reverse-mode members; its steps are sign
    steps of the decaying size learning_rate * SCALES["cs"]. It needs smooth > 0, at
    least two members, and C_S as the only gradient variable (t0 profiled).

    Returns an iterate, the losses and the full history; each record holds loss,
    cs/eps/t0 and d loss / d name of the gradient variables, and with an ensemble the
    member losses. The iterate is the one with the lowest (smoothed) loss for the "ad"
    estimator, whose steps can wander off a minimum; for "values" it is the last one,
    where the step has decayed and the smoothed gradient is near zero: the losses of a
    few members still scatter by 10-30 % between nearby C_S, so the lowest of them
    would pick a point of the basin at random.
    """
    names = sorted(theta0)
    for k in names:
        if k not in FIT_NAMES:
            raise ValueError(f"cannot fit {k!r}; choose from {', '.join(FIT_NAMES)}")
    if nodes < 1:
        raise ValueError(f"nodes must be at least 1, not {nodes}")
    if not 0 < decay <= 1:
        raise ValueError(f"decay must be in (0, 1], not {decay}")
    profiled = profile_t0 and "t0" in names
    problem = dataclasses.replace(problem, profile_t0=profiled)
    free = [k for k in names if not (k == "t0" and profiled)]
    xi, wts = smoothing_nodes(nodes) if smooth > 0 else (np.zeros(1), np.ones(1))
    if smooth > 0 and "cs" not in free:
        raise ValueError("smoothing acts on C_S: fit cs")
    if estimator not in ESTIMATORS:
        raise ValueError(f"unknown estimator {estimator!r}; choose {' or '.join(ESTIMATORS)}")
    if ad_mode not in AD_MODES:
        raise ValueError(f"unknown AD mode {ad_mode!r}; choose {' or '.join(AD_MODES)}")
    if estimator == "values" and (smooth <= 0 or nodes < 2 or free != ["cs"]):
        raise ValueError(
            "the values estimator needs smoothing (smooth > 0, nodes >= 2) and C_S as "
            "the only gradient variable (t0 profiled)"
        )
    dtype = problem.scene.dtype
    u = {k: jnp.asarray(theta0[k] / SCALES[k], dtype) for k in free}
    if estimator == "ad":
        vg = Adaptive(lambda pb: value_and_grad(pb, ad_mode), problem,
                      flags=lambda out: out[0][1]["flags"])  # fmt: skip
    else:
        forward = Adaptive(_member_losses, problem, flags=lambda out: out[1]["flags"])

    def evaluate_values(theta):
        """evaluate_ad() for the values estimator: the members in one vmapped forward call."""
        cs = np.abs(float(theta["cs"]) + smooth * xi)  # reflected: L is even in C_S
        vals, aux = forward(jnp.asarray(cs, dtype))
        loss, g = smoothed_from_values(vals, xi, wts, smooth)
        return loss, {"cs": g}, float(np.dot(wts, np.asarray(aux["t0"]))), list(map(float, vals))

    def evaluate_ad(theta):
        """(loss, gradients, t0, member losses), smoothed over the ensemble."""
        loss, grads, t0s, each = 0.0, {k: 0.0 for k in free}, [], []
        for x, w in zip(xi, wts, strict=True):
            th = dict(theta)
            sign = 1.0
            if "cs" in th:
                c = float(th["cs"]) + smooth * x
                sign = -1.0 if c < 0 else 1.0
                th["cs"] = jnp.asarray(abs(c), dtype)
            (val, aux), g = vg(th)
            each.append(float(val))
            loss += w * float(val)
            for k in free:
                grads[k] += w * float(g[k]) * (sign if k == "cs" else 1.0)
            t0s.append(float(aux["t0"]))
        return loss, grads, float(np.dot(wts, t0s)), each

    evaluate = evaluate_values if estimator == "values" else evaluate_ad
    rate = optax.cosine_decay_schedule(learning_rate, max(iterations, 1), alpha=decay)
    # The values estimator's derivative is smooth along the path but its size varies
    # tenfold (0.05 at C_S = 0.13, 0.005 near the minimum on Koshizuka & Oka): Adam's
    # momentum carried a twin fit (nx = 6) from 0.2 to 0.223 with no way back at the
    # decayed rate, and without momentum its running scale shrank the steps until a
    # start at 0.13 stalled short of the minimum. Sign steps of the decaying size walk
    # to where the derivative changes sign and settle there within the last step.
    opt = optax.sign_sgd(rate) if estimator == "values" else optax.adam(rate)
    state = opt.init(u)
    history: list[dict] = []
    best = None
    t_start = time.perf_counter()
    for it in range(iterations + 1):
        theta = {k: u[k] * SCALES[k] for k in free}
        loss, grads, t0, each = evaluate(theta)
        if not np.isfinite(loss):
            raise FloatingPointError(f"loss is not finite at iteration {it}: theta {theta}")
        rec = {"iteration": it, "loss": loss, **{k: float(v) for k, v in theta.items()}}
        rec["learning_rate"] = float(rate(it))
        if profiled:
            rec["t0"] = t0
        rec.update({f"grad_{k}": grads[k] for k in free})
        if len(each) > 1:
            rec["member_losses"] = each
        history.append(rec)
        if callback:
            callback(rec)
        if best is None or loss < best["loss"]:
            best = rec
        if it == iterations or not free:
            break
        if estimator == "values" and grads["cs"] == 0.0:
            break  # C_S = 0 (the reflected members agree): every later step is this one
        gu = {k: jnp.asarray(grads[k] * SCALES[k], dtype) for k in free}
        upd, state = opt.update(gu, state, u)
        u = optax.apply_updates(u, upd)
        u = {k: jnp.clip(u[k], BOUNDS[k][0] / SCALES[k], BOUNDS[k][1] / SCALES[k]) for k in free}
    if estimator == "values":
        best = history[-1]
    return FitResult(
        theta={k: best[k] for k in names},
        loss_initial=history[0]["loss"],
        loss_final=best["loss"],
        history=history,
        seconds=time.perf_counter() - t_start,
    )


def _member_losses(problem: Problem):
    """jit(vmap(C_S -> (loss, aux))): forward runs of the loss at several C_S values."""
    from calibrate.loss import make_loss

    loss = make_loss(problem)
    return jax.jit(jax.vmap(lambda c: loss({"cs": c})))


class Profile(NamedTuple):
    """A loss landscape: loss, d loss / d name and the t0 used (s), one per value."""

    loss: np.ndarray
    grad: np.ndarray
    t0: np.ndarray


def profile(
    problem: Problem,
    name: str,
    values,
    *,
    fixed: dict[str, float] | None = None,
    grad: bool = True,
):
    """Loss and d loss / d name at each value, in one vmapped, compiled call.

    With ``problem.profile_t0`` each point uses its best t0 (the profiled loss);
    otherwise t0 is ``fixed.get("t0", 0)``. The derivative in the one parameter is a
    forward-mode JVP (2D nx = 10 `les`, float64, seven C_S values: 19.9 s against
    34.9 s for reverse mode, the same numbers). With ``grad=False`` only the forward
    runs are made and the gradients are NaN. Returns a Profile of numpy arrays.
    """
    from calibrate.loss import make_loss, run_adapting

    fixed = dict(fixed or {})
    dtype = problem.scene.dtype

    def run(pb):
        loss = make_loss(pb)

        def one(v):
            theta = {**{k: jnp.asarray(x, dtype) for k, x in fixed.items()}, name: v}
            if not grad:
                val, aux = loss(theta)
                return (val, jnp.full_like(val, jnp.nan), aux["t0"]), aux["flags"]
            val, dval, aux = jax.jvp(lambda x: loss({**theta, name: x}), (v,),
                                     (jnp.ones_like(v),), has_aux=True)  # fmt: skip
            return (val, dval, aux["t0"]), aux["flags"]

        return jax.jit(jax.vmap(one))(jnp.asarray(values, dtype))

    out, _ = run_adapting(run, problem)
    return Profile(*(np.asarray(a) for a in out))


def refine_grid(scan, count: int, *, cut: float = 2 * 20.0, bounds=None):
    """C_S values across the bottom of a coarse scan: ``count`` evenly from half a
    coarse step below the lowest to half a step above the highest point within ``cut``
    of its minimum, inside ``bounds``, less those the scan already ran to within
    uncertainty.CS_TOL (a value at a bound, or on the coarse grid, would only repeat a
    run with the same result). bounds: by default C_S's BOUNDS, reaching up to the
    scan's own largest value where that lies past them."""
    from calibrate.uncertainty import distinct

    c, f = np.asarray(scan.cs, float), np.asarray(scan.nll, float)
    if bounds is None:
        bounds = (BOUNDS["cs"][0], max(BOUNDS["cs"][1], float(c.max())))
    order = np.argsort(c)
    c, f = c[order], f[order]
    low = c[f - f.min() <= cut]
    half = 0.5 * (float(np.min(np.diff(c))) if len(c) > 1 else 0.05)
    lo, hi = max(bounds[0], low.min() - half), min(bounds[1], low.max() + half)
    values = np.linspace(lo, hi, count)
    return values[distinct(values, taken=c)]


def scan_fit(problem: Problem, cs_values, *, refine: int = 0, evaluate=None, callback=None):
    """Fit C_S by the profile likelihood instead of gradient steps: the ensemble NLL
    (problem.likelihood) minimised over t0 at each of ``cs_values`` (one ensemble run
    each, uncertainty.profile_scan), then ``refine`` more values across the bottom of
    that scan (refine_grid), and uncertainty.scan_estimate of all the points: C_S and
    t0 with their spreads. Independent of any start, and blind to the derivative's
    noise past the predictability horizon; it costs one forward ensemble per value.
    Returns (FitResult with theta {cs, t0}, the ProfileScan, the ScanEstimate)."""
    from calibrate.uncertainty import history_evaluator, profile_scan, scan_estimate

    if not problem.likelihood:
        raise ValueError("the scan fit minimises the ensemble likelihood: set likelihood")
    pb = dataclasses.replace(problem, profile_t0=True)
    ev = history_evaluator(pb) if evaluate is None else evaluate
    t_start = time.perf_counter()
    history = []

    def record(c, f, s):
        rec = {"iteration": len(history), "loss": f, "cs": c, "t0": s, "learning_rate": 0.0}
        history.append(rec)
        if callback:
            callback(rec)

    def scan_of(values):
        return profile_scan(pb, values, evaluate=ev, callback=record)

    scan = scan_of(cs_values)
    more = refine_grid(scan, refine)
    if len(more):
        scan = scan.merged(scan_of(more))
    est = scan_estimate(scan)
    best = min(history, key=lambda r: r["loss"])
    res = FitResult(theta={"cs": est.cs, "t0": est.t0}, loss_initial=history[0]["loss"],
                    loss_final=best["loss"], history=history,
                    seconds=time.perf_counter() - t_start)  # fmt: skip
    return res, scan, est


def joint_scan_fit(problems, cs_values, *, refine: int = 0, evaluate=None, callback=None):
    """One C_S for several experiments, a t0 for each: the sum of their profile NLLs
    (each problems[k] a likelihood Problem with its own scene, data and t0; their
    members are independent, so the NLLs add), scanned on ``cs_values`` and then
    ``refine`` values across the bottom of the sum (refine_grid). callback(k, cs, nll,
    t0) after every run; evaluate: one cs -> (t, histories) per problem (default
    uncertainty.history_evaluator). Each experiment's NLL is tempered by its own Birge ratio
    (uncertainty.scan_estimate) before the sum. Returns (each problem's ProfileScan,
    the summed ProfileScan, one ScanEstimate per problem: the same C_S +- sigma, and
    that experiment's t0 +- sigma and Birge ratio under the joint profile)."""
    from calibrate.uncertainty import (
        ProfileScan,
        birge_ratio,
        history_evaluator,
        profile_scan,
        scan_estimate,
    )

    pbs = [dataclasses.replace(pb, profile_t0=True) for pb in problems]
    if not pbs or not all(pb.likelihood for pb in pbs):
        raise ValueError("the joint scan adds ensemble likelihoods: set likelihood on each")
    evs = [history_evaluator(pb) for pb in pbs] if evaluate is None else list(evaluate)

    def scan_all(values):
        out = []
        for k, (pb, ev) in enumerate(zip(pbs, evs, strict=True)):
            cb = (lambda c, f, s, k=k: callback(k, c, f, s)) if callback else None
            out.append(profile_scan(pb, values, evaluate=ev, callback=cb))
        return out

    def total(scans):
        # Each experiment's NLL tempered by its own Birge ratio (scan_estimate).
        nll = sum(s.nll / birge_ratio(s) for s in scans)
        return ProfileScan(scans[0].cs, nll, scans[0].t0, scans[0].t0_curvature)

    scans = scan_all(np.asarray(cs_values, float))
    values = refine_grid(total(scans), refine)
    if len(values):
        more = scan_all(values)
        scans = [s.merged(m) for s, m in zip(scans, more, strict=True)]
    joint = total(scans)
    est = [scan_estimate(ProfileScan(joint.cs, joint.nll, s.t0, s.t0_curvature / birge_ratio(s)),
                         temper=False)._replace(birge=birge_ratio(s))
           for s in scans]  # fmt: skip
    return scans, joint, est
