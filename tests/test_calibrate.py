"""Calibration: the soft front, gradients against finite differences, and a twin fit."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from calibrate import data
from calibrate.cli import main as calibrate_main
from calibrate.front import soft_max


def test_soft_front_converges_to_the_hard_maximum_and_is_exact_for_a_level_face():
    x = jnp.asarray(np.random.default_rng(0).uniform(0, 1, 500))
    errs = [float(jnp.max(x)) - float(soft_max(x, tau)) for tau in (1e-2, 1e-3, 1e-4)]
    assert all(e >= 0 for e in errs)
    assert errs[0] > errs[1] > errs[2] and errs[2] < 1e-4
    # A column face: 40 particles level with the front and a lattice behind it. The
    # log-sum-exp would put the front tau log 40 = 1.8 dx ahead; this stays within
    # the lattice offset dx e^(-2) / (1 - e^(-2)) = 0.157 dx behind it.
    dx, tau = 1.0, 0.5
    face = jnp.asarray(np.repeat(-dx * np.arange(20.0), 40))
    assert float(soft_max(face, tau)) == pytest.approx(-0.1565 * dx, abs=1e-3)
    assert float(soft_max(jnp.zeros(40), tau)) == pytest.approx(0.0, abs=1e-12)


def test_datasets_load_with_their_length_scale():
    ko = data.load("koshizuka-oka-1996")
    mm = data.load("martin-moyce-1952-n2")
    assert ko.L == 0.146 and mm.L == 0.05715
    assert ko.Z[0] == 1.0 and np.all(np.diff(ko.T) > 0)
    with pytest.raises(ValueError, match="unknown dataset"):
        data.load("nope")


def test_best_shift_recovers_a_known_delay_and_minimises_the_loss():
    from calibrate.loss import Problem, best_shift, loss_from_history
    from jaxsph.scenes import dam_break

    d = data.load("koshizuka-oka-1996")
    pb = Problem(scene=dam_break(nx=4), data=d)
    t = jnp.linspace(0.0, 0.4, 400)
    for delay in (0.0, 0.0123, 0.0371):
        # A front that runs `delay` s ahead of the data: the best t0 is that delay.
        x = jnp.interp(t + delay, jnp.asarray(d.t), jnp.asarray(d.Z)) * d.L
        t0 = float(best_shift(pb, t, x))
        assert t0 == pytest.approx(delay, abs=2e-4)
        grid = np.linspace(*pb.t0_range, 2001)
        brute = float(jnp.min(jax.vmap(loss_from_history, (None, None, None, 0))(pb, t, x, grid)))
        assert float(loss_from_history(pb, t, x, t0)) <= brute + 1e-6
    # A front behind the data would need t0 < 0, which the bounds exclude.
    x = jnp.interp(t - 0.01, jnp.asarray(d.t), jnp.asarray(d.Z)) * d.L
    assert float(best_shift(pb, t, x)) == pytest.approx(0.0, abs=1e-9)


@pytest.mark.slow
def test_gradcheck_ad_matches_finite_differences(tmp_path):
    out = tmp_path / "g.json"
    rc = calibrate_main(["gradcheck", "--nx", "6", "--dt", "2e-4", "--t-end", "0.1",
                         "--json", str(out)])  # fmt: skip
    assert rc == 0
    res = json.loads(out.read_text())
    cs = res["params"]["cs"]
    assert cs["rel_err"] <= 0.05 and abs(cs["ad"]) > 0
    # Forward mode (one JVP per parameter) against the same central difference.
    fd = cs["fd"][f"{cs['best_step']:g}"]
    assert cs["ad_forward"] == pytest.approx(fd, rel=0.05)


@pytest.mark.slow
def test_synthetic_twin_recovers_cs(tmp_path):
    """The fit loop against a twin, in forward mode (half the time of reverse mode
    here; both are checked against finite differences by the gradcheck test), with the
    paper's step and continuity. With the `les` preset's continuity (`xsph`) the exact
    gradient of this one run leads the same loop to 0.135 (docs/calibration.md)."""
    mode = "forward"
    out = tmp_path / "fit.json"
    rc = calibrate_main(["fit", "--method", "gradient", "--members", "1", "--nx", "6",
                         "--dt", "2e-4", "--synthetic", "0.2",
                         "--init-cs", "0.1", "--params", "cs", "--iterations", "12",
                         "--learning-rate", "0.5", "--ad-mode", mode,
                         "--integrator", "pc", "--continuity", "particle",
                         "--json", str(out)])  # fmt: skip
    assert rc == 0
    res = json.loads(out.read_text())
    assert res["ad_mode"] == mode
    assert res["cs"] == pytest.approx(0.2, rel=0.05)
    assert res["loss_final"] < res["loss_initial"]
    assert res["at_bounds"] == {}  # an interior minimum is not reported as pinned


def test_smoothed_derivative_from_values_is_exact_for_a_cubic():
    from calibrate.fit import smoothed_from_values, smoothing_nodes

    xi, w = smoothing_nodes(3)  # exact for L(c + s xi) xi up to degree 5 in xi
    a, b, c, s = 2.0, -0.5, 0.3, 0.05
    vals = a * (c + s * xi) ** 3 + b * (c + s * xi)
    loss, grad = smoothed_from_values(vals, xi, w, s)
    assert loss == pytest.approx(a * (c**3 + 3 * c * s**2) + b * c, rel=1e-12)
    assert grad == pytest.approx(3 * a * (c**2 + s**2) + b, rel=1e-12)
    # Even in C_S about 0 (the reflected evaluations at C_S = 0): exactly no slope.
    assert smoothed_from_values(np.abs(s * xi) ** 1.5 + 0.1, xi, w, s)[1] == 0.0


@pytest.mark.slow
def test_values_estimator_twin_recovers_cs(tmp_path):
    out = tmp_path / "fit.json"
    rc = calibrate_main(["fit", "--method", "gradient", "--members", "1", "--nx", "6",
                         "--dt", "2e-4", "--synthetic", "0.2",
                         "--init-cs", "0.1", "--params", "cs", "--iterations", "12",
                         "--learning-rate", "0.5", "--smooth", "0.01", "--nodes", "2",
                         "--estimator", "values", "--json", str(out)])  # fmt: skip
    assert rc == 0
    res = json.loads(out.read_text())
    assert res["estimator"] == "values"
    assert res["cs"] == pytest.approx(0.2, rel=0.05)
    assert calibrate_main(["fit", "--method", "gradient", "--estimator", "values",
                           "--params", "cs,eps"]) == 2  # fmt: skip


@pytest.mark.slow
def test_values_fit_that_reaches_cs_0_stops_there(tmp_path):
    """A twin whose target is C_S = 0: the sign steps reach the bound, where the
    reflected members agree and the derivative is exactly 0; the fit stops."""
    out = tmp_path / "fit.json"
    rc = calibrate_main(["fit", "--method", "gradient", "--members", "1", "--nx", "6",
                         "--dt", "2e-4", "--synthetic", "0", "--init-cs",
                         "0.04", "--params", "cs", "--iterations", "12", "--learning-rate", "1",
                         "--smooth", "0.02", "--nodes", "3", "--estimator", "values",
                         "--json", str(out)])  # fmt: skip
    assert rc == 0
    res = json.loads(out.read_text())
    assert res["cs"] == 0.0 and res["at_bounds"] == {"cs": "lower"}
    assert len(res["history"]) < 13 and res["history"][-1]["grad_cs"] == 0.0


def test_a_fit_on_a_bound_is_flagged():
    from calibrate.fit import at_bounds
    from calibrate.loss import BOUNDS

    hi = BOUNDS["cs"][1]
    assert at_bounds({"cs": hi, "t0": 0.0, "eps": 0.5}) == {"cs": "upper", "t0": "lower"}
    assert at_bounds({"cs": 0.999 * hi, "t0": 1e-3}) == {}
    # a scan over [0, 0.8] puts C_S = 0.49 inside the values it ran, not on the bound 0.4
    scanned = dict(BOUNDS, cs=(0.0, 0.8))
    assert at_bounds({"cs": 0.49, "t0": 1e-3}, bounds=scanned) == {}
    assert at_bounds({"cs": 0.8, "t0": 1e-3}, bounds=scanned) == {"cs": "upper"}


def test_fit_rejects_bad_input(capsys):
    assert calibrate_main(["fit", "--params", "cs,zeta"]) == 2
    assert "zeta" in capsys.readouterr().err
    assert calibrate_main(["fit", "--method", "gradient", "--init-cs", "0"]) == 2
    assert "stationary" in capsys.readouterr().err


@pytest.mark.slow
def test_profile_derivative_matches_a_central_difference_of_its_losses():
    """`profile`'s forward-mode derivative of the profiled loss (the best t0 at each
    C_S) at C_S = 0.2 against central differences, steps 1e-3 and 3e-4, of the losses
    that `profile(grad=False)` (forward runs only) gives: 2D nx = 6, float64,
    dt = 2e-4 s, the Koshizuka & Oka record to 0.1 s. Over the whole record the loss at
    nx = 6 has kinks at this scale (one-sided slopes 1.33 and 0.64 for steps of 3e-3)."""
    import dataclasses

    from calibrate.fit import profile
    from calibrate.loss import Problem
    from jaxsph.scenes import dam_break

    sc = dam_break(nx=6, dt=2e-4, precision="float64")
    d = data.load("koshizuka-oka-1996").window(t_max=0.1)
    pb = dataclasses.replace(Problem(scene=sc, data=d), profile_t0=True)
    g = float(profile(pb, "cs", [0.2]).grad[0])
    steps = np.array([1e-3, 3e-4])
    fwd = profile(pb, "cs", np.concatenate([0.2 - steps, 0.2 + steps]), grad=False)
    assert np.all(np.isnan(fwd.grad)) and np.all((0.0 <= fwd.t0) & (fwd.t0 <= 0.05))
    fd = (fwd.loss[2:] - fwd.loss[:2]) / (2 * steps)
    assert abs(g) > 0
    np.testing.assert_allclose(g, fd, rtol=0.05)


def test_adaptive_rebuilds_for_a_grown_scene_and_keeps_the_result():
    """A fit's compiled function is rebuilt (and its call repeated) while its output
    reports an overflow, and kept once the flags are clean."""
    import dataclasses

    from calibrate.loss import Adaptive, Problem
    from jaxsph.neighbors import NEIGHBOR_OVERFLOW
    from jaxsph.scenes import dam_break

    scene = dam_break(nx=6)
    tight = dataclasses.replace(scene, config=scene.config.replace(k_cap=8))
    built = []

    def build(pb):
        built.append(pb.scene.config.k_cap)
        return lambda: pb.scene.config.k_cap

    f = Adaptive(build, Problem(scene=tight, data=data.load("koshizuka-oka-1996")),
                 flags=lambda k: NEIGHBOR_OVERFLOW if k < 20 else 0)  # fmt: skip
    assert f() == 24 and built == [8, 12, 17, 24]  # k_cap -> ceil(1.3 k) + 1
    assert f() == 24 and built == [8, 12, 17, 24] and f.problem.scene.config.k_cap == 24


def test_json_output_is_standard_json(tmp_path):
    """NaN (a scan fit's absent Hessian) and inf are written as null, not as the
    non-standard NaN that strict JSON readers refuse."""
    from calibrate.cli import _write_json

    path = tmp_path / "fit.json"
    _write_json(str(path), {"h": [[float("nan"), 1.0]], "x": float("inf"), "n": 3})
    text = path.read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {"h": [[None, 1.0]], "x": None, "n": 3}
