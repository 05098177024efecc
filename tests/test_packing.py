"""A settled start (jaxsph.packing): an equilibrium that is stable, and stays at rest."""

import dataclasses
import math

import jax.numpy as jnp
import numpy as np
import pytest

from jaxsph.driver import simulate
from jaxsph.modes import linear_modes
from jaxsph.packing import settle
from jaxsph.scenes import dam_break, hydrostatic


@pytest.mark.slow
@pytest.mark.parametrize("model,bound", [("sph", 0.05), ("les", 0.2)])
def test_settled_tank_is_an_equilibrium_without_a_static_unstable_mode(model, bound):
    """On the square lattice the still tank has static modes growing at 9.0/s (`sph`)
    and 6.5/s (`les`) at nx = 6. Settled, it is an equilibrium to 1e-6 m/s^2 with no
    static unstable mode: `sph` is neutral (its fastest mode grows at 0.008/s), and in
    `les` XSPH, which moves the particles with a velocity the continuity equation
    does not see, leaves oscillating modes growing at 0.046/s; the bound allows 7-fold
    in 10 s."""
    lattice = linear_modes(hydrostatic(nx=6, model=model, precision="float64"))
    assert lattice.growth > 6.0 and lattice.eigenvalues[0].imag == 0.0
    sc = hydrostatic(nx=6, model=model, precision="float64", settle=True,
                     settle_densities="continuity")  # fmt: skip
    assert float(jnp.max(jnp.abs(sc.state.velocity))) == 0.0
    modes = linear_modes(sc)
    assert modes.residual < 1e-6
    assert modes.growth < bound
    static = modes.eigenvalues[np.abs(modes.eigenvalues.imag) < 1e-6]
    assert static.real.max() < 1e-3


@pytest.mark.slow
def test_settle_leaves_a_saddle_that_the_descent_stops_on():
    """Without jitter the descent from the nx = 6 lattice stops at once (250 iterations) on
    its symmetric equilibrium, a saddle with a static mode growing at 6.5/s. The saddle
    probe kicks it by up to 0.01 dx a component: the particles slide 0.55 dx away, and
    the next kick finds a minimum, which the dense eigenvalue problem confirms: no static
    unstable mode. From the usual jittered start the probe finds a minimum at once and
    keeps the packing as it was."""
    sc = hydrostatic(nx=6, model="les", precision="float64")
    saddle, info = settle(sc, jitter=0.0, probe=False, densities="continuity")
    assert info.escapes == -1
    modes = linear_modes(saddle)
    assert modes.residual < 1e-6 and modes.growth > 6.0 and modes.eigenvalues[0].imag == 0.0
    left, info = settle(sc, jitter=0.0, densities="continuity")
    assert info.escapes == 1 and info.residual < 1e-6
    modes = linear_modes(left)
    static = modes.eigenvalues[np.abs(modes.eigenvalues.imag) < 1e-6]
    assert static.real.max() < 1e-3 and modes.growth < 0.2
    probed, info = settle(sc, densities="continuity")
    unprobed, _ = settle(sc, probe=False, densities="continuity")
    assert info.escapes == 0
    np.testing.assert_array_equal(probed.state.position, unprobed.state.position)


@pytest.mark.slow
def test_settled_tank_stays_at_rest_for_10_s():
    """The paper's `les` model from the settled start, 10 s (100,000 steps) at nx = 6:
    on the lattice a static mode grows at 6.5/s there (e-folding in 0.15 s); settled,
    max |v| stays below 1e-6 sqrt(g H0). (The bed pressure of a packing is a statistic of its
    disorder, reported across seeds in docs/stability.md, not a bar for 72 particles.)"""
    sc = hydrostatic(nx=6, model="les", precision="float64", settle=True,
                     settle_densities="continuity")  # fmt: skip
    res = simulate(sc, t_end=10.0, save_every=1.0, keep_frames=True)
    assert res.frames[-1]["t"] == pytest.approx(10.0)
    v_ref = math.sqrt(sc.config.g * sc.meta["H0"])
    vmax = max(float(np.max(np.linalg.norm(f["velocity"], axis=1))) for f in res.frames)
    assert vmax < 1e-6 * v_ref


@pytest.mark.slow
def test_hydrostatic_densities_settle_into_a_stable_packing_that_carries_its_weight():
    """settle(densities='hydrostatic') sets each particle's density to that of water at
    rest at its height while the positions relax, so the packing holds the hydrostatic
    pressure, rho0 g H0 at the bed. What it must also show is the momentum balance:
    the pressure equals the weight of the water above each particle, which the
    relaxation does not impose (the heights are free). At nx = 6 (72 particles), seeds
    0 and 1, the lower half's pressure over its load is 1.0071 and 0.9987; the default
    relaxation by continuity leaves 0.981 and 0.980. The densities' check holds by
    construction where no probe escaped (it checks that each column's depth is H0).
    Seed 1's packing is a minimum (no static mode grows), and a 10 s `les` run from it
    stays at rest, its bed pressure within 1e-3 of rho0 g H0 (the line through the
    pressures reads 0.9996: the hydrostatic profile of a compressible fluid is not
    quite straight)."""
    from jaxsph.packing import compressible_hydrostatic_density
    from jaxsph.stability import bed_pressure_fit, load_ratio

    for seed in (0, 1):
        sc = hydrostatic(nx=6, model="les", precision="float64", settle=True,
                         settle_seed=seed, settle_densities="hydrostatic")  # fmt: skip
        c, m = sc.config, sc.meta
        info = m["settled"]
        assert info["densities"] == "hydrostatic" and info["escapes"] == 0
        assert info["residual"] < 1e-6
        y = sc.state.position[:, 1]
        rho = compressible_hydrostatic_density(c, y, m["H0"])
        np.testing.assert_allclose(sc.state.density, rho, rtol=1e-12)
        frame = {"position": sc.state.position, "density": sc.state.density}
        assert load_ratio(c, m, frame) == pytest.approx(1.0, abs=0.015)
    modes = linear_modes(sc)
    static = modes.eigenvalues[np.abs(modes.eigenvalues.imag) < 1e-6]
    assert modes.residual < 1e-6 and static.real.max() < 1e-3
    res = simulate(sc, t_end=10.0, save_every=1.0, keep_frames=True)
    assert res.frames[-1]["t"] == pytest.approx(10.0)
    v_ref = math.sqrt(c.g * m["H0"])
    vmax = max(float(np.max(np.linalg.norm(f["velocity"], axis=1))) for f in res.frames)
    assert vmax < 1e-6 * v_ref
    p_bed, _, _ = bed_pressure_fit(c, res.frames[-1], H0=m["H0"], length=m["tank_length"])
    assert p_bed == pytest.approx(1.0, abs=1e-3)


def test_settle_refuses_water_that_is_not_at_rest():
    sc = hydrostatic(nx=4)
    moving = dataclasses.replace(sc, state=sc.state._replace(velocity=sc.state.velocity + 0.1))
    with pytest.raises(ValueError, match="velocities must be 0"):
        settle(moving)
    with pytest.raises(ValueError, match="jitter must be a number >= 0"):
        settle(sc, jitter=-0.1)
    with pytest.raises(ValueError, match="densities must be one of continuity, hydrostatic"):
        settle(sc, densities="summation")
    with pytest.raises(ValueError, match="not from a scene settled already"):
        settle(hydrostatic(nx=4, settle=True, settle_seed=9), densities="hydrostatic")
    with pytest.raises(ValueError, match="a column with a free side collapses"):
        dam_break(nx=4, settle=True)


def _case(name: str, particles: int, extra: str):
    from jaxsph import casefile

    text = open(casefile.shipped()[name]).read()
    assert "particles = 20" in text
    return casefile.loads(text.replace("particles = 20", f"particles = {particles}") + extra)


def test_case_file_start_settle_is_the_settled_scene():
    scene = _case("hydrostatic_2d.toml", 4, "\n[start]\nsettle = true\nseed = 2\n").scene()
    ref = hydrostatic(nx=4, settle=True, settle_seed=2)
    np.testing.assert_array_equal(scene.state.position, ref.state.position)
    np.testing.assert_array_equal(scene.state.density, ref.state.density)
    assert scene.meta["settled"]["seed"] == 2
    assert scene.meta["settled"]["densities"] == "hydrostatic"  # the default


def test_a_recorded_start_settled_with_other_densities_is_not_reused():
    """A run file's settled start is read in place of a relaxation (--resume, --packing)
    only where it was settled the same way: the densities are part of the packing."""
    from jaxsph.io import SettledStart
    from jaxsph.packing import Settled, start_problem

    info = Settled(iterations=10, residual=1e-7, jitter=0.1, seed=0, mean_drop_dx=0.0)
    old = SettledStart({k: v for k, v in info._asdict().items() if k != "densities"}, {},
                       np.zeros((1, 2)), np.zeros(1))  # fmt: skip
    # a file from before the field settled by continuity
    assert start_problem(old, jitter=0.1, seed=0, densities="continuity") is None
    why = start_problem(old, jitter=0.1, seed=0, densities="hydrostatic")
    assert why == "settled with densities continuity, not hydrostatic"
    new = old._replace(fields=info._replace(densities="hydrostatic")._asdict())
    assert start_problem(new, jitter=0.1, seed=0, densities="hydrostatic") is None


def test_case_file_refuses_to_settle_a_dam_break():
    from jaxsph.casefile import CaseError

    with pytest.raises(CaseError, match="start.settle: settle needs water near rest"):
        _case("dam_break_2d.toml", 4, "\n[start]\nsettle = true\n").scene()
