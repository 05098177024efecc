"""Section 3's step limits at run time: the maxima they use against brute force, and
a forward run that says so when its dt breaks them (and stays silent when it does not)."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxsph import integrate
from jaxsph.driver import simulate
from jaxsph.physics import eddy_viscosity_field, pair_speed, rates
from jaxsph.scenes import dam_break, fluid_blob, hydrostatic


def test_step_ratios_equal_brute_force_on_a_random_blob():
    sc = fluid_blob(n=10, speed=0.5, precision="float64")
    c, s = sc.config, sc.state
    table = integrate._table(c, s, sc.walls)
    x, v = np.asarray(s.position), np.asarray(s.velocity)
    r = x[:, None, :] - x[None, :, :]
    r2 = np.sum(r * r, axis=-1)
    vr = np.sum((v[:, None, :] - v[None, :, :]) * r, axis=-1)
    near = (r2 > 0) & (r2 < (2 * c.h) ** 2)
    mu = np.max(np.where(near, c.h * np.abs(vr) / (r2 + 0.01 * c.h**2), 0.0))
    assert mu > 0.5  # random velocities of 0.5 m/s: the pair term is not small
    assert float(pair_speed(c, s, sc.walls, table)) == pytest.approx(mu, rel=1e-12)

    out, mx = rates(c, sc.params, s, sc.walls, table, maxima=True)
    acc = np.max(np.linalg.norm(np.asarray(out.velocity), axis=1))
    assert float(mx.acc) == pytest.approx(acc, rel=1e-12)
    _, mx2 = integrate.pc_step(c, sc.params, s, sc.walls, table, maxima=True)
    assert float(mx2.acc) == pytest.approx(acc, rel=1e-12)  # the predictor's, at phi^n
    nu_t = np.asarray(eddy_viscosity_field(c, sc.params, s, sc.walls, table))
    assert float(mx.nu_t) == pytest.approx(nu_t.max(), rel=1e-12) and nu_t.max() > 0

    ratios = np.asarray(integrate.step_ratios(c, sc.params, jnp.asarray(mu), mx))
    nu = float(sc.params.nu) + nu_t.max()
    expect = [c.dt * (c.c0 + mu) / (0.3 * c.h), c.dt * np.sqrt(acc / c.h) / 0.3,
              c.dt * nu / (0.125 * c.h**2)]  # fmt: skip
    np.testing.assert_allclose(ratios, expect, rtol=1e-12)
    # stable_dt is the same formula on host floats, with |dv/dt| = g.
    lim = integrate.stable_dt(c, sc.params, v_max=mu, nu_t_max=float(nu_t.max()))
    force = 0.3 * np.sqrt(c.h / c.g) if c.physics.gravity else np.inf
    np.testing.assert_allclose([c.dt / lim[0], lim[1], c.dt / lim[2]],
                               [expect[0], force, expect[2]], rtol=1e-12)  # fmt: skip


@pytest.mark.slow
def test_a_run_past_the_acoustic_limit_says_so():
    # The default dt at nx = 8 is the paper's 1e-4 s: 0.34 of the limit at rest, and
    # below it through the collapse. Near the limit at rest, the flow breaks it.
    ok = simulate(dam_break(nx=8, precision="float64"), t_end=0.2, save_every=0.05)
    assert 0.3 < ok.dt_ratios[0] < 1.0 and max(ok.dt_ratios) < 1.0
    assert not any("step limit" in m for m in ok.log)

    sc = dam_break(nx=8, precision="float64")
    limit = min(integrate.stable_dt(sc.config, sc.params))
    sc = dam_break(nx=8, precision="float64", dt=0.98 * limit)
    res = simulate(sc, t_end=0.2, save_every=0.05)
    assert res.dt_ratios[0] > 1.0
    said = [m for m in res.log if "breaks the acoustic step limit" in m]
    assert len(said) == 1, res.log  # said once, when it first happens


def test_a_run_from_python_writes_its_step_count_and_step_ratios(tmp_path):
    import jaxsph

    # Still water: the acoustic ratio is dt c0 / (0.3 h) up to the pair speed of
    # velocities near zero, so the file must hold that value, not a default.
    sc = hydrostatic(nx=6, precision="float64")
    c = sc.config
    path = str(tmp_path / "still.h5")
    writer = jaxsph.Writer(path, scene=sc)
    res = simulate(sc, t_end=0.02, save_every=0.01, writer=writer)
    writer.close()
    attrs = jaxsph.read(path).attrs
    assert attrs["n_steps"] == res.n_steps == round(0.02 / c.dt)
    assert attrs["t_end"] == pytest.approx(0.02, rel=1e-12)
    rest = c.dt * c.c0 / (0.3 * c.h)
    assert attrs["dt_over_acoustic_limit"] == pytest.approx(rest, rel=1e-3)
    for k, r in zip(integrate.LIMITS, res.dt_ratios, strict=True):
        assert attrs[f"dt_over_{k}_limit"] == float(r)
    assert attrs["run_s"] > 0 and attrs["compile_s"] >= 0
