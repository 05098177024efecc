"""The time step (integrate.pc_step): the paper's predictor-corrector against its
analytic step factor, the position-Verlet option's neutrality, and both integrators'
second-order convergence."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsph.driver import simulate
from jaxsph.integrate import neighbor_table, pc_step
from jaxsph.modes import linear_modes, step_factor, step_growth
from jaxsph.scenes import dam_break, hydrostatic
from jaxsph.state import State

OMEGA_DT = 0.6


@pytest.fixture(scope="module")
def wave():
    """A settled still tank (an equilibrium of the discrete equations; nx = 4, `les`
    with C_S = 0, whose nu_t is second order at rest) and its fastest sound wave."""
    sc = hydrostatic(
        nx=4, model="les", precision="float64", settle=True, settle_densities="continuity"
    ).with_params(cs=0.0)
    modes = linear_modes(sc, vectors=True)
    i = int(np.argmax(modes.eigenvalues.imag))
    c = sc.config
    n, d = sc.state.position.shape
    scale = np.concatenate([np.full(n * d, c.dx), np.full(n * d, c.c0), np.full(n, c.rho0)])
    v = modes.vectors[:, i] / np.max(np.abs(modes.vectors[:, i]) / scale)
    return sc, modes.eigenvalues[i], v, scale


def _flat(s):
    return np.concatenate([np.ravel(s.position), np.ravel(s.velocity), np.ravel(s.density)])


def _run_wave(wave, integrator: str, checkpoints):
    """The wave's complex amplitude after each checkpoint's number of steps at omega dt
    = OMEGA_DT, over its amplitude at the start."""
    sc, lam, v, scale = wave
    dt = OMEGA_DT / abs(lam)
    c = sc.config.replace(dt=dt, physics=dataclasses.replace(sc.config.physics,
                                                             integrator=integrator))  # fmt: skip
    n, d = sc.state.position.shape
    basis = np.stack([v, np.conj(v)], axis=1) / scale[:, None]

    def amplitude(dz):  # the wave's part of dz (a real vector)
        return np.linalg.lstsq(basis, (dz / scale).astype(complex), rcond=None)[0][0]

    # A real perturbation along the wave, at a phase where it moves and compresses.
    dz0 = 1e-7 * np.real((1.0 - 1.0j) * v)
    z = jnp.asarray(_flat(sc.state) + dz0)
    pert = State(z[: n * d].reshape(n, d), z[n * d : 2 * n * d].reshape(n, d), z[2 * n * d :])
    table = neighbor_table(c, sc.state, sc.walls)
    step = jax.jit(lambda s: pc_step(c, sc.params, s, sc.walls, table))
    ref, out = sc.state, []
    for k in range(1, max(checkpoints) + 1):
        ref, pert = step(ref), step(pert)
        if k in checkpoints:
            out.append(amplitude(_flat(pert) - _flat(ref)) / amplitude(dz0))
    return dt, np.asarray(out)


@pytest.mark.slow
def test_predictor_corrector_scales_a_sound_wave_by_its_analytic_step_factor(wave):
    """The paper's predictor-corrector is the explicit midpoint rule: a step multiplies
    a linear mode of eigenvalue lambda by G = 1 + z + z^2 / 2 (z = lambda dt), so an
    undamped sound wave grows by |G|^2 = 1 + (omega dt)^4 / 4 a step. The real step,
    40 of them at omega dt = 0.6, scales the wave by G^40 (1.89-fold)."""
    lam = wave[1]
    assert abs(lam.real) < 1e-9 * abs(lam)  # undamped
    dt, (ratio,) = _run_wave(wave, "pc", (40,))
    g = step_factor(lam, dt) ** 40
    assert abs(g) == pytest.approx(1.89, abs=0.01)
    assert abs(ratio) / abs(g) == pytest.approx(1.0, abs=1e-3)
    assert np.angle(ratio / g) == pytest.approx(0.0, abs=1e-4)
    assert step_growth(lam, dt) == pytest.approx((OMEGA_DT**4 / 8) / dt, rel=0.05)


@pytest.mark.slow
def test_verlet_keeps_the_sound_wave_amplitude(wave):
    """integrator 'verlet' is position Verlet on a linear oscillation: the amplitude
    stays within 1 +- (omega dt)^2 / 8 (the map's invariant ellipse against the
    exact one) instead of growing 588-fold in 400 steps as with 'pc'."""
    _, ratios = _run_wave(wave, "verlet", (40, 100, 200, 400))
    assert np.all(np.abs(np.abs(ratios) - 1.0) < OMEGA_DT**2 / 8)


@pytest.mark.slow
@pytest.mark.parametrize("integrator", ["pc", "verlet"])
def test_the_step_is_second_order(integrator):
    """The 2D dam break (nx = 6, float64) to 0.04 s: halving dt quarters the largest
    position error against dt = 2.5e-5 s (measured ratios 4.14-4.23)."""
    final = {}
    for dt in (4e-4, 2e-4, 1e-4, 2.5e-5):
        sc = dam_break(nx=6, precision="float64", dt=dt,
                       physics_overrides=dict(integrator=integrator))  # fmt: skip
        final[dt] = np.asarray(simulate(sc, t_end=0.04, save_every=0.04,
                                        keep_frames=True).frames[-1]["position"])  # fmt: skip
    err = [np.max(np.abs(final[dt] - final[2.5e-5])) for dt in (4e-4, 2e-4, 1e-4)]
    assert 3.6 < err[0] / err[1] < 4.6
    assert 3.6 < err[1] / err[2] < 4.6


@pytest.mark.slow
def test_still_water_at_nx20_keeps_a_small_disturbance_only_with_verlet():
    """The settled nx = 20 tank (float64, `les` with the paper's continuity, the paper's
    dt = 1e-4 s), its velocities
    set to seeded noise of 1.4e-5 sqrt(g H0) at most. The fastest sound waves grow at
    1.9/s under the predictor-corrector (modes.step_growth), so in 2 s the largest
    velocity grows over 3-fold (a scratch run: 5.4-fold); with 'verlet' it does not
    grow (0.8-fold)."""
    settled = hydrostatic(
        nx=20, model="les", precision="float64", settle=True, settle_densities="continuity"
    )
    v_ref = np.sqrt(settled.config.g * settled.meta["H0"])
    noise = np.random.default_rng(1).standard_normal(settled.state.velocity.shape)
    start = settled.state._replace(velocity=jnp.asarray(noise * 1e-5 * v_ref / 3.0))
    growth = {}
    for integrator in ("pc", "verlet"):
        c = settled.config.replace(physics=dataclasses.replace(
            settled.config.physics, integrator=integrator, continuity="particle"))  # fmt: skip
        sc = dataclasses.replace(settled, config=c, state=start)
        frames = simulate(sc, t_end=2.0, save_every=1.0, keep_frames=True).frames
        vmax = [float(np.max(np.linalg.norm(f["velocity"], axis=1))) for f in frames]
        growth[integrator] = vmax[-1] / vmax[0]
    assert growth["pc"] > 3.0
    assert growth["verlet"] < 1.5
