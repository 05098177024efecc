"""The ensemble likelihood, its t0 profile, the Laplace uncertainty and the horizon."""

import dataclasses
import math

import jax.numpy as jnp
import numpy as np
import pytest

from calibrate.fit import scan_fit
from calibrate.likelihood import best_t0, nll_from_histories
from calibrate.loss import Problem
from calibrate.uncertainty import (
    _t0_derivatives,
    horizon,
    joint_spread,
    linearised_parts,
    linearised_spread,
    profile_interval,
    profile_scan,
    uncertainty,
)
from jaxsph.experiments import Dataset

L = 0.146


@pytest.fixture(scope="module")
def scene():
    """No scene: these tests give the histories, so the NLL never simulates."""
    return None


def _problem(scene, t, z, sd, **kw):
    d = Dataset(name="linear", T=np.asarray(t) * math.sqrt(2 * 9.81 / L), Z=np.asarray(z),
                L=L, source="", Z_sd=np.asarray(sd))  # fmt: skip
    return Problem(scene=scene, data=d, likelihood=True, **kw)


def test_nll_is_the_gaussian_of_a_new_realisation_about_the_members_mean(scene):
    pb = _problem(scene, [0.1, 0.2], [1.5, 2.0], [0.1, 0.2])
    t = jnp.asarray([0.0, 0.1, 0.2, 0.3])
    # Two members; at t = 0.1 they read Z = 1.4 and 1.8, at t = 0.2 Z = 2.0 and 2.2.
    h = jnp.asarray([[1.0, 1.4, 2.0, 2.5], [1.0, 1.8, 2.2, 2.5]]) * L
    got = float(nll_from_histories(pb, t, (h,), 0.0))
    mu, var = np.array([1.6, 2.1]), np.array([0.08, 0.02])  # unbiased, ddof = 1
    # A new realisation's distance from a mean of 2 members: var (1 + 1/2).
    v = 1.5 * var + np.array([0.1, 0.2]) ** 2
    want = 0.5 * np.sum((mu - [1.5, 2.0]) ** 2 / v + np.log(2 * np.pi * v))
    assert got == pytest.approx(want, rel=1e-12)


def test_the_resolution_error_adds_a_fraction_of_dx_to_each_front_point_in_quadrature():
    import types

    dx = 0.2 * L  # so 0.5 dx is 0.1 in Z
    lattice = types.SimpleNamespace(config=types.SimpleNamespace(dx=dx))
    pb = _problem(lattice, [0.1, 0.2], [1.5, 2.0], [0.1, 0.2], resolution_error=0.5)
    t = jnp.asarray([0.0, 0.1, 0.2, 0.3])
    h = jnp.asarray([[1.0, 1.4, 2.0, 2.5], [1.0, 1.8, 2.2, 2.5]]) * L
    got = float(nll_from_histories(pb, t, (h,), 0.0))
    v = 1.5 * np.array([0.08, 0.02]) + np.array([0.1, 0.2]) ** 2 + 0.1**2
    want = 0.5 * np.sum((np.array([1.6, 2.1]) - [1.5, 2.0]) ** 2 / v + np.log(2 * np.pi * v))
    assert got == pytest.approx(want, rel=1e-12)


def _linear(t, speed, t0=0.0):
    """A front at Z = 1 until t0, then moving at ``speed`` (1/s)."""
    return 1.0 + speed * np.maximum(np.asarray(t) - t0, 0.0)


def test_t0_curvature_is_the_analytic_quadratic_of_a_linear_front(scene):
    td = np.array([0.05, 0.1, 0.15, 0.2])
    sd = np.array([0.02, 0.03, 0.04, 0.05])
    speed, delay = 8.0, 0.007
    pb = dataclasses.replace(_problem(scene, td, _linear(td, speed, delay), sd), profile_t0=True)
    t = np.linspace(0.0, 0.3, 301)
    hist = (jnp.asarray(_linear(t, speed) * L)[None],)
    # sum_i (Z(t_i - t0) - Z_i)^2 / (2 sd_i^2) with Z linear in t0: curvature sum speed^2 / sd^2.
    _, g, k = _t0_derivatives(pb, t, hist, delay)
    assert k == pytest.approx(np.sum(speed**2 / sd**2), rel=1e-9)
    assert abs(g) < 1e-6
    assert float(best_t0(pb, jnp.asarray(t), hist)) == pytest.approx(delay, abs=1e-6)


@pytest.mark.slow
def test_hessian_sigma_matches_the_profile_likelihood_width(scene):
    """A model front whose speed depends on C_S, three members with fixed offsets
    (common random numbers), data from C_S = 0.13, t0 = 5 ms: the Laplace sigma of C_S
    and the profile likelihood's half-width agree, and both bracket the truth."""
    td = np.linspace(0.03, 0.24, 8)
    sd = np.full(8, 0.05)
    t = np.linspace(0.0, 0.3, 601)
    offsets = np.array([-0.03, 0.0, 0.03])

    def evaluate(cs):
        speed = 12.0 - 20.0 * cs
        z = _linear(t, speed)[None] + offsets[:, None] * t[None] / 0.3
        return t, (z * L,)

    pb = _problem(scene, td, _linear(td, 12.0 - 20.0 * 0.13, 0.005), sd, profile_t0=True)
    u = uncertainty(pb, 0.13, step=0.02, evaluate=evaluate)
    # The members' variance grows with t, so log v moves the optimum a little.
    assert u.t0 == pytest.approx(0.005, abs=1e-4)
    assert 0 < u.cs_std < 0.1 and 0 < u.t0_std and -1 < u.corr < 1
    scan = profile_scan(pb, np.linspace(0.0, 0.26, 53), evaluate=evaluate)
    lo, hi = profile_interval(scan)
    assert lo < 0.13 < hi
    assert 0.5 * (hi - lo) == pytest.approx(u.cs_std, rel=0.05)
    # t0 known: the conditional sigma, smaller than the marginal one.
    u1 = uncertainty(pb, 0.13, t0=0.005, step=0.02, evaluate=evaluate, fit_t0=False)
    assert u1.cs_std < u.cs_std
    # The scan fit from a coarse grid (step 2.7 sigma) and 11 points across its bottom
    # gives the truth, the same sigma and t0's.
    res, scan, est = scan_fit(pb, np.linspace(0.0, 0.4, 9), refine=11, evaluate=evaluate)
    assert res.theta["cs"] == pytest.approx(0.13, abs=0.3 * u.cs_std) and len(scan.cs) == 20
    assert res.theta["t0"] == pytest.approx(0.005, abs=0.3 * u.t0_std)
    # The reference: exp(-NLL) on a dense (C_S, t0) grid, t0 >= 0 as the fit bounds it.
    import jax

    cs_grid, t0_grid = np.linspace(0.07, 0.19, 61), np.linspace(0.0, 0.02, 201)
    nll = np.array([jax.vmap(lambda s, c=c: nll_from_histories(
        pb, jnp.asarray(evaluate(c)[0]), (jnp.asarray(evaluate(c)[1][0]),), s))(
        jnp.asarray(t0_grid)) for c in cs_grid])  # fmt: skip
    w = np.exp(-(nll - nll.min()))
    w /= w.sum()
    wc, wt = w.sum(1), w.sum(0)
    sd_c = np.sqrt(np.sum(wc * (cs_grid - np.sum(wc * cs_grid)) ** 2))  # 0.0128
    sd_t = np.sqrt(np.sum(wt * (t0_grid - np.sum(wt * t0_grid)) ** 2))
    assert est.cs_std == pytest.approx(sd_c, rel=0.1)
    assert est.t0_std == pytest.approx(sd_t, rel=0.15)


def test_horizon_is_where_the_members_scatter_outgrows_their_mean():
    t = np.arange(6) * 0.01
    d = np.array([[0.0, -1.0, -1.1, 0.5, -3.0, 4.0], [0.0, -1.0, -0.9, -2.5, 3.0, -5.0]])
    # sd > |mean| from t = 0.03 on (t = 0 has sd = |mean| = 0: not more).
    assert horizon(t, d, window=0) == pytest.approx(0.03)
    assert horizon(t, d[:, :3], window=0) is None  # never past it within the window
    assert horizon(t, d[:1]) is None  # one member: no scatter to measure


def test_linearised_spread_predicts_the_scatter_of_fits_to_correlated_realisations():
    """A straight line fitted with the NLL's weights to realisations whose deviations
    are correlated in time (AR(1), rho 0.9, as a front that runs ahead stays ahead):
    over 1500 draws of 16 members and one 'experiment', the fitted intercept and slope
    scatter three times more than the independent-points curvature says, and
    linearised_spread, from each draw's 16 members alone, predicts that scatter."""
    rng = np.random.default_rng(0)
    p, m, draws = 40, 16, 1500
    t = np.linspace(0.0, 1.0, p)
    jac = np.stack([np.ones(p), t], 1)
    lag = np.abs(np.arange(p)[:, None] - np.arange(p)[None])
    chol = np.linalg.cholesky(0.01**2 * 0.9**lag)
    sd = np.full(p, 0.003)
    fits, predicted, independent = [], [], []
    for k in range(draws):
        members = (chol @ rng.standard_normal((p, m))).T
        data = chol @ rng.standard_normal(p) + sd * rng.standard_normal(p)
        d = members - members.mean(0)
        w = 1.0 / (d.var(0, ddof=1) * (1.0 + 1.0 / m) + sd**2)
        a = jac.T @ (w[:, None] * jac)
        fits.append(np.linalg.solve(a, jac.T @ (w * (data - members.mean(0)))))
        if k < 300:
            cov, ind = linearised_spread(jac, members, sd)
            predicted.append(np.diag(cov))
            independent.append(np.diag(ind))
    scatter = np.std(fits, 0)
    assert np.sqrt(np.mean(predicted, 0)) == pytest.approx(scatter, rel=0.12)
    assert np.all(np.sqrt(np.mean(independent, 0)) < scatter / 2.5)
    # Independent deviations: the two agree, and both predict the scatter.
    cov, ind = linearised_spread(jac, rng.standard_normal((4000, p)) * 0.01, sd)
    assert np.sqrt(np.diag(cov)) == pytest.approx(np.sqrt(np.diag(ind)), rel=0.05)


def test_joint_spread_predicts_the_scatter_of_a_joint_fit_to_two_experiments():
    """One shared parameter (the C_S-like slope) and an offset per experiment (its
    t0), fitted to two experiments at once with the NLL's weights, each experiment's
    divided by its Birge ratio as the joint profile does: the first's deviations are
    AR(1) with rho 0.9, the second's rho 0.6, each with an independent misfit (Birge
    ratios 2 and 4). Over 1500 draws joint_spread, from each draw's 32 members per
    experiment and the two ratios, predicts the scatter of all three fitted values
    (measured 3 %, 2 % and 6 % short; without the misfits' share 11 %, 8 % and 24 %
    short); the tempered curvature alone says half to two thirds of each. With fewer
    members the prediction falls short because the members that set the weights also
    estimate the scatter they are weighed by: measured 6-10 % at 16 members and 15-20 %
    at 8."""
    rng = np.random.default_rng(1)
    m, draws, beta = 32, 1500, (2.0, 4.0)
    exps = []
    for p, rho, shape in ((40, 0.9, lambda t: t), (25, 0.6, lambda t: t**2)):
        t = np.linspace(0.0, 1.0, p)
        lag = np.abs(np.arange(p)[:, None] - np.arange(p)[None])
        exps.append((np.stack([shape(t), np.ones(p)], 1),
                     np.linalg.cholesky(0.01**2 * rho**lag), np.full(p, 0.003)))  # fmt: skip
    v_true = [0.01**2 * (1.0 + 1.0 / m) + sd**2 for _, _, sd in exps]
    fits, predicted, independent = [], [], []
    for k in range(draws):
        a, g, parts = np.zeros((3, 3)), np.zeros(3), []
        for i, ((jac, chol, sd), b) in enumerate(zip(exps, beta, strict=True)):
            p = len(sd)
            members = (chol @ rng.standard_normal((p, m))).T
            misfit = np.sqrt((b - 1.0) * v_true[i]) * rng.standard_normal(p)
            data = chol @ rng.standard_normal(p) + sd * rng.standard_normal(p) + misfit
            d = members - members.mean(0)
            w = 1.0 / (d.var(0, ddof=1) * (1.0 + 1.0 / m) + sd**2) / b
            at = np.ix_([0, i + 1], [0, i + 1])
            a[at] += jac.T @ (w[:, None] * jac)
            g[[0, i + 1]] += jac.T @ (w * (data - members.mean(0)))
            parts.append(linearised_parts(jac, members, sd))
        fits.append(np.linalg.solve(a, g))
        if k < 300:
            cov, ind = joint_spread(parts, beta)
            predicted.append(np.diag(cov))
            independent.append(np.diag(ind))
    scatter = np.std(fits, 0)
    assert np.sqrt(np.mean(predicted, 0)) == pytest.approx(scatter, rel=0.12)
    assert np.all(np.sqrt(np.mean(independent, 0)) < scatter / 1.4)
    # One experiment: the single fit's widening, sqrt((f^2 + beta - 1) / beta).
    jac, chol, sd = exps[0]
    members = (chol @ rng.standard_normal((len(sd), m))).T
    cov1, ind1 = linearised_spread(jac, members, sd)
    cov, ind = joint_spread([linearised_parts(jac, members, sd)], [4.0])
    f2 = np.diag(cov1) / np.diag(ind1)
    assert np.diag(cov) / np.diag(ind) == pytest.approx((f2 + 3.0) / 4.0, rel=1e-9)


def _members(mean, sd):
    """Two members whose mean and sample sd are the given series."""
    a = np.asarray(sd) / np.sqrt(2.0)
    return np.stack([mean + a, mean - a])


def test_horizon_ignores_a_brief_return_below_the_mean_and_keeps_a_lasting_one():
    # The scatter doubles every 15 ms and passes the mean (1) at t = 0.1 s; then it
    # dips below it for 9 ms (as the nx = 20 members did at 0.217-0.226 s), or for 40 ms.
    t = np.round(np.arange(0.0, 0.3, 0.0006), 10)
    sd = 2.0 ** ((t - 0.1) / 0.015)
    mean = np.ones_like(t)
    brief = np.where((t > 0.2165) & (t < 0.2255), 0.9, sd)
    assert horizon(t, _members(mean, sd)) == pytest.approx(0.1, abs=0.0006)
    assert horizon(t, _members(mean, brief)) == pytest.approx(0.1, abs=0.0006)
    assert horizon(t, _members(mean, brief), window=0) == pytest.approx(0.2256, abs=0.0006)
    lasting = np.where((t > 0.2) & (t < 0.24), 0.9, sd)
    assert horizon(t, _members(mean, lasting)) == pytest.approx(0.24, abs=0.0012)


def _small_problem(**kw):
    from jaxsph.experiments import load
    from jaxsph.scenes import dam_break

    sc = dam_break(nx=6, dt=2e-4, precision="float64", column_width=0.05715)
    d = load("martin-moyce-1952-n2").window(t_max=0.09)
    return Problem(scene=sc, data=d, likelihood=True, observables=("front", "height"), **kw)


@pytest.mark.slow
def test_nll_derivative_in_cs_matches_finite_differences():
    """Forward mode (one JVP through the vmapped ensemble) and reverse mode against a
    central difference, before the horizon (the first 90 ms)."""
    import jax

    from calibrate.loss import make_loss, value_and_grad

    pb = _small_problem(members=2, jitter=0.05, seed=0)
    theta = {"cs": jnp.asarray(0.15), "t0": jnp.asarray(0.002)}
    (val, aux), g_fwd = value_and_grad(pb, "forward")(theta)
    (_, _), g_rev = value_and_grad(pb, "reverse")(theta)
    assert int(aux["flags"]) == 0 and np.isfinite(float(val))
    nll = jax.jit(lambda c: make_loss(pb)({**theta, "cs": c})[0])
    h = 1e-3
    fd = (float(nll(0.15 + h)) - float(nll(0.15 - h))) / (2 * h)
    assert float(g_fwd["cs"]) == pytest.approx(fd, rel=0.05)
    assert float(g_rev["cs"]) == pytest.approx(fd, rel=0.05)
    # And in t0, exactly on the stored histories: against a central difference too.
    nt = jax.jit(lambda s: make_loss(pb)({**theta, "t0": s})[0])
    fd_t = (float(nt(0.002 + 1e-5)) - float(nt(0.002 - 1e-5))) / 2e-5
    assert float(g_fwd["t0"]) == pytest.approx(fd_t, rel=1e-3)


def test_a_cached_run_is_read_back_by_a_new_evaluator_of_the_same_problem_only(tmp_path):
    """history_evaluator(cache=DIR) writes each run as it finishes; a later evaluator
    of the same problem (built anew) reads it back instead of running: the file's
    values, changed here, are what it returns, for a C_S within CS_TOL too. The key
    tells apart the problems whose histories differ."""
    from calibrate.uncertainty import history_evaluator, problem_key

    pb = _small_problem(members=2, jitter=0.05, seed=0)
    t, hist = history_evaluator(pb, cache=str(tmp_path))(0.1)
    files = sorted(tmp_path.iterdir())
    assert [f.name for f in files] == [f"{problem_key(pb)}_0.1.npz"]
    with np.load(files[0]) as z:
        stored = dict(z)
    stored["h0"] = stored["h0"] + 1.0
    np.savez(files[0], **stored)
    again = _small_problem(members=2, jitter=0.05, seed=0)
    assert problem_key(again) == problem_key(pb)
    t2, hist2 = history_evaluator(again, cache=str(tmp_path))(0.1 + 1e-12)
    np.testing.assert_array_equal(t2, t)
    np.testing.assert_array_equal(hist2[0], hist[0] + 1.0)
    np.testing.assert_array_equal(hist2[1], hist[1])
    others = [dataclasses.replace(pb, seed=1), dataclasses.replace(pb, members=3),
              dataclasses.replace(pb, jitter=0.1), dataclasses.replace(pb, observables=("front",)),
              dataclasses.replace(pb, scene=pb.scene.with_params(eps=0.3))]  # fmt: skip
    keys = {problem_key(p) for p in others}
    assert len(keys) == len(others) and problem_key(pb) not in keys
    # C_S is not in the key: the scene's own C_S does not change which runs are read.
    same = dataclasses.replace(pb, scene=pb.scene.with_params(cs=0.3))
    assert problem_key(same) == problem_key(pb)


@pytest.mark.slow
def test_synthetic_data_carry_the_stated_measurement_noise():
    from calibrate.cli import synthetic_problem
    from calibrate.likelihood import series
    from calibrate.uncertainty import history_evaluator

    pb = _small_problem(members=1, jitter=0.0, seed=0)
    twin = synthetic_problem(pb, 0.13, t0=0.005)
    t, hist = history_evaluator(pb)(0.13)  # unjittered: the twin's realisation
    z = []
    for s_true, s_syn, h in zip(series(pb), series(twin), hist, strict=True):
        model = np.interp(s_true.t - 0.005, t, h[0]) / s_true.scale
        np.testing.assert_allclose(s_syn.sd, s_true.sd)
        z.append((s_syn.y - model) / s_true.sd)
    z = np.concatenate(z)
    # Standard normal residuals (n = 15): a chi-square per point far from 0 and from 3.
    assert len(z) >= 10 and 0.2 < np.mean(z**2) < 2.5 and abs(np.mean(z)) < 1.0
    assert np.all(np.abs(z) < 5)


def test_fit_refuses_a_height_the_dataset_lacks(capsys):
    from calibrate.cli import main

    assert main(["fit", "--observables", "front,height"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no height series" in err[0]
    assert main(["fit", "--observables", "front,depth"]) == 2


@pytest.mark.slow
def test_fit_with_an_ensemble_reports_sigma_and_horizon(tmp_path):
    import json

    from calibrate.cli import main

    out = tmp_path / "fit.json"
    rc = main(["fit", "--method", "gradient", "--nx", "6", "--dt", "2e-4",
               "--data", "martin-moyce-1952-n2",
               "--observables", "front,height", "--members", "2", "--iterations", "1",
               "--ad-mode", "forward", "--json", str(out)])  # fmt: skip
    assert rc == 0
    res = json.loads(out.read_text())
    assert res["members"] == 2 and res["likelihood"] and res["observables"] == ["front", "height"]
    assert res["cs_std"] is not None and res["cs_std"] > 0
    assert res["t0_std"] is not None and -1 <= res["corr_cs_t0"] <= 1
    assert res["horizon_s"] is None or 0 < res["horizon_s"] < 0.2
    assert res["cs_widening"] > 0 and res["t0_widening"] > 0


def _profile(c, f, t0, k0):
    from calibrate.uncertainty import ProfileScan

    return ProfileScan(np.asarray(c, float), np.asarray(f, float), np.asarray(t0, float),
                       np.full(len(c), float(k0)))  # fmt: skip


def test_a_refined_scan_runs_and_counts_each_c_s_once():
    """The refined grid of a scan whose bottom spans 0-0.35 lands on the coarse 0.15
    and 0.30 a last bit off (np.linspace over two ranges): those are the coarse runs,
    so refine_grid leaves them out, and merging keeps one point per value."""
    from calibrate.fit import refine_grid
    from calibrate.uncertainty import CS_TOL

    coarse = np.linspace(0.0, 0.4, 9)
    scan = _profile(coarse, np.where(coarse < 0.36, 0.0, 100.0), np.zeros(9), 1e7)
    raw = np.linspace(0.0, 0.375, 11)
    assert np.sum(np.isin(raw, coarse)) == 1 and np.sum(np.isclose(raw, coarse[:, None])) == 3
    more = refine_grid(scan, 11)
    assert len(more) == 8
    assert np.min(np.abs(more[:, None] - coarse[None, :])) > 1e-3
    near = _profile(coarse[[3, 6]] + 2e-17 + np.array([0.0, 1e-12]), [5.0, 5.0], [0.0, 0.0], 1.0)
    both = scan.merged(near)
    assert len(both.cs) == 9 and np.all(np.diff(both.cs) > CS_TOL)
    assert np.array_equal(both.nll, scan.nll)  # this scan's points kept


def test_a_scan_past_the_bound_of_c_s_refines_where_its_profile_turns():
    """A scan lowest at 0.4, the optimiser's bound, refines no further than 0.4; the
    same profile scanned on to 0.8 turns at 0.6, and the refined grid covers that
    bottom, past 0.4, instead of piling up at the bound."""
    from calibrate.fit import refine_grid

    def nll(c):
        return (c - 0.6) ** 2 / (2 * 0.1**2)

    short = np.linspace(0.0, 0.4, 9)
    more = refine_grid(_profile(short, nll(short), np.zeros(9), 1e7), 11, cut=3.0)
    assert more.max() <= 0.4 and more.min() > 0.25
    wide = np.linspace(0.0, 0.8, 9)
    more = refine_grid(_profile(wide, nll(wide), np.zeros(9), 1e7), 11, cut=3.0)
    assert more.min() < 0.4 < 0.6 < more.max() <= 0.8


def test_scan_estimate_of_a_noisy_quadratic_profile_and_its_monte_carlo_error():
    """NLL = (c - 0.15)^2 / (2 0.02^2) + noise of sd 1, t0*(c) = 5 ms - 0.05 (c - 0.15)
    with d2 NLL / dt0^2 = 1e7: the Gaussian's moments, t0_std^2 = 1/k0 + 0.05^2 0.02^2,
    corr = -0.05 * 0.02 / t0_std; and the reported Monte-Carlo errors of C_S and of t0
    (which moves with it along t0*) are the estimates' actual scatter over 40 draws of
    the noise (within 35 %)."""
    from calibrate.uncertainty import scan_estimate

    c = np.linspace(0.09, 0.21, 13)
    t0 = 0.005 - 0.05 * (c - 0.15)
    rng = np.random.default_rng(3)
    est = []
    for _ in range(40):
        f = (c - 0.15) ** 2 / (2 * 0.02**2) + rng.standard_normal(len(c))
        est.append(scan_estimate(_profile(c, f, t0, 1e7)))
    cs = np.array([e.cs for e in est])
    mc = np.median([e.cs_mc for e in est])
    assert abs(cs.mean() - 0.15) < 3 * cs.std() / np.sqrt(len(cs))
    assert cs.std() == pytest.approx(mc, rel=0.35)
    t_mc = np.median([e.t0_mc for e in est])
    assert np.std([e.t0 for e in est]) == pytest.approx(t_mc, rel=0.35)
    assert t_mc == pytest.approx(0.05 * mc, rel=0.1)  # |dt0*/dc| = 0.05
    noiseless = scan_estimate(_profile(c, (c - 0.15) ** 2 / (2 * 0.02**2), t0, 1e7))
    assert noiseless.cs == pytest.approx(0.15, abs=1e-4) and noiseless.cs_mc < 1e-9
    assert noiseless.t0_mc < 1e-9
    assert noiseless.cs_std == pytest.approx(0.02, rel=0.02)  # cut at +-3 sigma: 0.0197
    assert noiseless.cs_laplace == pytest.approx(0.02, rel=1e-3)
    want_t = np.sqrt(1e-7 + (0.05 * 0.02) ** 2)
    assert noiseless.t0 == pytest.approx(0.005, abs=1e-6)
    assert noiseless.t0_std == pytest.approx(want_t, rel=0.03)
    assert noiseless.corr == pytest.approx(-0.05 * 0.02 / want_t, rel=0.03)


def test_scan_estimate_of_a_flat_bottomed_profile_is_its_likelihood_spread():
    """NLL = ((c - 0.15) / 0.04)^4 from 15 points: a quartic fit reproduces it, the
    sigma is the spread of exp(-NLL) (analytic: 0.04 sqrt(Gamma(3/4) / Gamma(1/4)) =
    0.0234), and the Laplace sigma (curvature 0 at the minimum) is not that."""
    from calibrate.uncertainty import scan_estimate

    c = np.linspace(0.05, 0.25, 15)
    e = scan_estimate(_profile(c, ((c - 0.15) / 0.04) ** 4, np.zeros(15), 1e7))
    assert e.degree == 4 and e.cs == pytest.approx(0.15, abs=1e-4)
    want = 0.04 * math.sqrt(math.gamma(0.75) / math.gamma(0.25))
    assert e.cs_std == pytest.approx(want, rel=0.02)
    assert not e.cs_laplace < 2 * want  # NaN or far wider: no curvature at the bottom


def _linear_problem(scene, speed_at, sd, delay):
    """Data of a front Z = 1 + speed (t - delay), speed = speed_at(0.13); the model's
    front moves at speed_at(C_S) from t = 0; one member (var = 0, so the NLL is the
    weighted least squares of the stated errors)."""
    td = np.linspace(0.03, 0.24, 8)
    pb = _problem(scene, td, _linear(td, speed_at(0.13), delay), np.full(8, sd), profile_t0=True)
    t = np.linspace(0.0, 0.3, 601)
    return pb, lambda cs: (t, (_linear(t, speed_at(cs))[None] * L,))


def _moments(c, f):
    """Mean and sd of exp(-f) on the dense uniform grid c."""
    w = np.exp(-(f - f.min()))
    w /= w.sum()
    mu = np.sum(w * c)
    return mu, np.sqrt(np.sum(w * (c - mu) ** 2))


@pytest.mark.slow
def test_joint_scan_adds_the_experiments_information_and_keeps_a_t0_each(scene):
    """Two experiments of one C_S, each front linear in C_S, their gate delays 5 and
    2 ms: from a coarse scan and 15 refined points, each fit and the joint one give the
    mean (within 0.1 sigma) and spread (within 15 %) of exp(-NLL) of a dense scan
    (121 points) of their own profile or of the sum of both, each experiment keeps its
    own t0, and the joint sigma is below either alone."""
    from calibrate.fit import joint_scan_fit

    a, ev_a = _linear_problem(scene, lambda c: 12.0 - 20.0 * c, 0.05, 0.005)
    b, ev_b = _linear_problem(scene, lambda c: 9.0 - 8.0 * c, 0.03, 0.002)
    grid, dense = np.linspace(0.0, 0.4, 9), np.linspace(0.0, 0.3, 121)
    exact, single = [], []
    for pb, ev in ((a, ev_a), (b, ev_b)):
        _, _, est = scan_fit(pb, grid, refine=15, evaluate=ev)
        exact.append(profile_scan(pb, dense, evaluate=ev).nll)
        mu, sd = _moments(dense, exact[-1])
        # The profile has a kink where the best t0 reaches its bound 0, which a
        # polynomial follows only roughly.
        assert est.cs == pytest.approx(mu, abs=0.1 * sd) and est.birge == 1.0
        assert est.cs_std == pytest.approx(sd, rel=0.15)
        single.append(est.cs_std)
    scans, joint, est = joint_scan_fit([a, b], grid, refine=15, evaluate=[ev_a, ev_b])
    mu, sd = _moments(dense, exact[0] + exact[1])
    assert est[0].cs == pytest.approx(mu, abs=0.1 * sd) and abs(mu - 0.13) < sd
    assert est[0].cs_std == pytest.approx(sd, rel=0.15) and sd < min(single)
    assert est[0].t0 == pytest.approx(0.005, abs=0.2 * est[0].t0_std)
    assert est[1].t0 == pytest.approx(0.002, abs=0.2 * est[1].t0_std)
    assert len(scans) == 2 and np.allclose(joint.nll, scans[0].nll + scans[1].nll)


def test_a_misfit_beyond_the_errors_widens_sigma_by_the_birge_factor():
    """The same quadratic profile with chi^2 = 4 (points - 2) at its minimum: sigma
    and t0's spread double (B = 4); with chi^2 below its degrees of freedom nothing
    changes (B = 1)."""
    from calibrate.uncertainty import ProfileScan, scan_estimate

    c = np.linspace(0.0, 0.3, 31)  # +-3.75 sigma of the widened profile
    f = (c - 0.15) ** 2 / (2 * 0.02**2)
    t0, k0 = 0.004 - 0.05 * (c - 0.15), np.full(31, 1e7)
    fit = ProfileScan(c, f, t0, k0, np.full(31, 10.0), 12)
    bad = ProfileScan(c, f, t0, k0, np.full(31, 40.0), 12)
    e1, e4 = scan_estimate(fit), scan_estimate(bad)
    assert e1.birge == 1.0 and e4.birge == pytest.approx(4.0)
    assert e4.cs == pytest.approx(e1.cs, abs=1e-6)
    assert e4.cs_std == pytest.approx(2 * e1.cs_std, rel=0.05)
    assert e4.t0_std == pytest.approx(2 * e1.t0_std, rel=0.05)


@pytest.mark.slow
def test_martin_moyce_agrees_with_the_nx10_ensemble_within_its_errors_and_resolution():
    """At the command line's fit of Martin & Moyce's front and height (nx = 10, 8
    members, C_S = 0.017, t0 = 9.3 ms) the misfit chi^2 per point is about 2 once the
    model's resolution error (dx / sqrt(12)) joins the table's rounding error; without
    it one early front point lies 20-30 sd off and chi^2 / dof is above 20."""
    from calibrate.likelihood import chi2_from_histories
    from calibrate.loss import RESOLUTION_ERROR
    from calibrate.uncertainty import history_evaluator
    from jaxsph.experiments import load
    from jaxsph.scenes import dam_break

    sc = dam_break(nx=10, precision="float64", column_width=0.05715)
    pb = Problem(scene=sc, data=load("martin-moyce-1952-n2"), likelihood=True,
                 observables=("front", "height"), members=8, jitter=0.05,
                 resolution_error=RESOLUTION_ERROR)  # fmt: skip
    t, hist = history_evaluator(pb)(0.0168)
    t, hist = jnp.asarray(t), tuple(jnp.asarray(h) for h in hist)
    chi2, n = chi2_from_histories(pb, t, hist, 0.00933)
    bare, _ = chi2_from_histories(dataclasses.replace(pb, resolution_error=0.0), t, hist, 0.00933)
    assert n == 23 and chi2 / (n - 2) < 3.0 and bare / (n - 2) > 20.0


@pytest.mark.slow
def test_the_default_scan_fit_and_the_joint_fit_report_sigma(tmp_path):
    """The command line's default method end to end at nx = 5 (2 members, 3 + 3 C_S
    values): C_S +- sigma inside the bounds, the Birge ratio of the Martin & Moyce
    misfit (far above 1 at this resolution), the scanned profile; and the joint fit of
    both datasets, one C_S and a t0 each, its widening and its figure of the
    profiles."""
    import json

    from calibrate.cli import main

    # The paper's step and continuity: with the preset's, Martin & Moyce's t0 at nx = 5
    # has no curvature at its minimum here (t0 +- nan).
    small = ["--nx", "5", "--dt", "2e-4", "--members", "2", "--scan", "3", "--refine", "3",
             "--integrator", "pc", "--continuity", "particle"]  # fmt: skip
    out = tmp_path / "fit.json"
    rc = main(["fit", *small, "--data", "martin-moyce-1952-n2", "--observables",
               "front,height", "--resolution-error", "0", "--json", str(out)])  # fmt: skip
    assert rc == 0
    res = json.loads(out.read_text())
    assert res["method"] == "scan" and 0 <= res["cs"] <= 0.4
    assert 0 < res["cs_std"] < 0.4 and res["cs_mc"] >= 0 and res["birge"] > 1
    assert len(res["profile"]["cs"]) >= 5 and res["t0_std"] > 0
    joint, figure = tmp_path / "joint.json", tmp_path / "joint.png"
    rc = main(["fit", *small, "--data", "koshizuka-oka-1996,martin-moyce-1952-n2",
               "--observables", "front,height", "--resolution-error", "0", "--json",
               str(joint), "--plot", str(figure)])  # fmt: skip
    assert rc == 0 and figure.stat().st_size > 0
    both = json.loads(joint.read_text())
    assert set(both["t0"]) == {"koshizuka-oka-1996", "martin-moyce-1952-n2"}
    assert both["observables"] == [["front"], ["front", "height"]]
    assert 0 < both["cs_std"] < 0.4 and both["birge"]["martin-moyce-1952-n2"] > 1
    # The joint sigmas carry the realisations' widening (never below 1).
    assert both["cs_widening"] >= 1.0 and set(both["t0_widening"]) == set(both["t0"])
