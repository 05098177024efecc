"""Gauges as observables of the calibration: gauge data files, their window, the
derivative of the likelihood through a gauge, and a twin fitted through a gauge alone."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from calibrate.loss import Problem, make_loss, value_and_grad
from jaxsph.experiments import GAUGE_DATA, Series, load, load_gauge
from jaxsph.gauges import Pressure

G = 9.81
A = 0.05715  # Martin & Moyce's a (m)


def test_the_shipped_column_series_is_martin_and_moyces_height_table_in_si():
    """The gauge file is Table 6 of the shipped dataset in s and m: t = tau / sqrt(g/a),
    h = 2 a H, and the same stated errors, so either route weighs a point alike."""
    h = load("martin-moyce-1952-n2").height
    g = load_gauge("martin-moyce-1952-n2-column.csv", "column")
    assert g.kind == GAUGE_DATA and g.name == "column" and g.scale == 1.0
    np.testing.assert_allclose(g.t, h.t, atol=1e-6)  # the file has 6 decimals, in s
    np.testing.assert_allclose(g.y, h.y * h.scale, atol=1e-6)  # h = H n^2 a
    np.testing.assert_allclose(g.sd, h.sd * h.scale, rtol=1e-4)


def test_a_gauge_file_without_a_stated_error_is_refused(tmp_path):
    f = tmp_path / "p.csv"
    f.write_text("t,p\n0.1,100\n0.2,200\n")
    with pytest.raises(ValueError, match="states no measurement error"):
        load_gauge(str(f), "p")


def _series(name, t, y, sd):
    t = np.asarray(t, float)
    return Series(kind=GAUGE_DATA, t=t, y=np.asarray(y, float), sd=np.full_like(t, sd),
                  scale=1.0, name=name)  # fmt: skip


def test_gauge_points_share_the_fronts_window():
    """Past the last front point kept (front near the far wall) the tank's reflection
    changes every series, so a gauge's points end there, as the height's do."""
    d = load("koshizuka-oka-1996")
    t_last = float(d.window().t[-1])
    w = d.with_gauges(_series("p", [0.05, t_last, t_last + 0.05], [1, 2, 3], 1.0)).window()
    np.testing.assert_array_equal(w.gauges[0].t, [0.05, t_last])
    with pytest.raises(ValueError, match="already has a series"):
        d.with_gauges(_series("front", [0.1], [1], 1.0))


def _pressure_problem(*, t_max, value=np.zeros_like, **kw):
    """2D nx = 6 Koshizuka column, float64, a pressure gauge on the bed under the column
    (x = L / 4), its data value(t) (Pa) every 10 ms from 20 ms to ``t_max``."""
    from jaxsph.scenes import dam_break

    L = 0.146
    sc = dam_break(nx=6, precision="float64").with_gauges(Pressure("p", (0.25 * L, 0.0)))
    t = np.arange(0.02, t_max + 1e-9, 0.01)
    d = load("koshizuka-oka-1996").with_gauges(_series("p", t, value(t), 50.0))
    return Problem(scene=sc, data=d, likelihood=True, observables=("p",), **kw)


@pytest.mark.slow
def test_nll_through_a_pressure_gauge_has_the_finite_difference_derivative():
    """d NLL / d C_S of a bed-pressure series by forward mode against a central
    difference, before the horizon (the first 90 ms)."""
    rho_g_h = 1000.0 * G * 0.292  # the column's hydrostatic bed pressure (Pa)
    pb = _pressure_problem(t_max=0.09, value=lambda t: rho_g_h * (1.0 - 2.0 * t),
                           members=2, jitter=0.05, seed=0)  # fmt: skip
    theta = {"cs": jnp.asarray(0.15), "t0": jnp.asarray(0.002)}
    (val, aux), grad = value_and_grad(pb, "forward")(theta)
    assert int(aux["flags"]) == 0 and np.isfinite(float(val))
    nll = jax.jit(lambda c: make_loss(pb)({**theta, "cs": c})[0])
    h = 1e-3
    fd = (float(nll(0.15 + h)) - float(nll(0.15 - h))) / (2 * h)
    assert abs(fd) > 1.0  # the bed pressure depends on C_S: the check is not 0 = 0
    assert float(grad["cs"]) == pytest.approx(fd, rel=0.05)


@pytest.mark.slow
def test_a_twin_through_a_bed_pressure_gauge_alone_prefers_the_true_cs():
    """Twin data from another realisation at C_S = 0.13 plus the stated noise (50 Pa),
    read through the bed-pressure gauge only: the profile NLL (t0 profiled) is lower
    at the truth than at either bound of C_S. Wired to the wrong series, or at the
    wrong times, the truth would not win."""
    from calibrate.cli import synthetic_problem
    from calibrate.likelihood import best_t0, nll_from_histories
    from calibrate.uncertainty import history_evaluator

    pb = _pressure_problem(t_max=0.2, members=4, jitter=0.05, seed=0, profile_t0=True)
    twin = synthetic_problem(pb, 0.13, t0=0.0)
    assert not np.allclose(twin.data.gauges[0].y, 0.0)
    ev = history_evaluator(twin)
    nll = {}
    for cs in (0.0, 0.13, 0.4):
        t, hist = ev(cs)
        t, hist = jnp.asarray(t), tuple(jnp.asarray(h) for h in hist)
        nll[cs] = float(nll_from_histories(twin, t, hist, best_t0(twin, t, hist)))
    assert nll[0.13] < nll[0.0] - 5.0 and nll[0.13] < nll[0.4] - 1.0, nll


@pytest.mark.slow
def test_fit_through_a_case_files_gauge_writes_its_observables(tmp_path):
    """calibrate fit --case FILE.toml --gauge-data NAME=FILE.csv: Martin & Moyce's
    column height read by the case's height gauge, with the front."""
    from calibrate.cli import main

    out = tmp_path / "fit.json"
    argv = ["fit", "--case", "martin_moyce_n2_2d.toml", "--data", "martin-moyce-1952-n2",
            "--gauge-data", "column=martin-moyce-1952-n2-column.csv", "--observables",
            "front,column", "--members", "2", "--scan", "3", "--refine", "0", "--json",
            str(out)]  # fmt: skip
    assert main(argv) == 0
    r = json.loads(out.read_text())
    assert r["observables"] == ["front", "column"] and r["nx"] == 10 and r["members"] == 2
    assert 0.0 <= r["cs"] <= 0.4 and math.isfinite(r["cs_std"])
