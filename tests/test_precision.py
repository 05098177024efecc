"""Precision 'mixed': float32 arithmetic over positions and densities held in float64.

A float32 step adds dt v to positions whose last digit is 3e-8 m at x = 0.3 m, so the
slow motion of water near rest (dt v ~ 1e-9 m) is rounded away, while the densities
record it; a mixed scene keeps it (docs/stability.md).
"""

import jax.numpy as jnp
import numpy as np

from jaxsph import casefile
from jaxsph.integrate import neighbor_table, pc_step
from jaxsph.scenes import hydrostatic


def _drift(precision: str, speed: float):
    """One step of the still tank with every particle moving at ``speed`` (m/s) in x:
    (the scene, the displacement of the particles' x over dt * speed)."""
    sc = hydrostatic(nx=4, model="sph", precision=precision)
    s = sc.state
    s = s._replace(velocity=jnp.zeros_like(s.velocity).at[:, 0].set(speed))
    table = neighbor_table(sc.config, s, sc.walls)
    new = pc_step(sc.config, sc.params, s, sc.walls, table)
    moved = np.asarray(new.position[:, 0], np.float64) - np.asarray(s.position[:, 0], np.float64)
    return sc, new, moved / (sc.config.dt * speed)


def test_a_mixed_scene_keeps_the_steps_float32_rounds_away():
    """At 1e-6 m/s a step moves a particle 1e-10 m: below float32's last digit at the
    tank's far end (x ~ 0.26 m, 3e-8 m), so the float32 positions there do not move at
    all; the mixed scene moves them by dt v to the accuracy of its float32 rates."""
    sc32, new32, ratio32 = _drift("float32", 1e-6)
    far = np.asarray(sc32.state.position[:, 0]) > 0.2
    assert far.sum() >= 4 and np.all(ratio32[far] == 0.0)
    scm, newm, ratiom = _drift("mixed", 1e-6)
    assert scm.state.position.dtype == jnp.float64 and scm.state.density.dtype == jnp.float64
    assert scm.state.velocity.dtype == jnp.float32 == scm.params.nu.dtype == scm.walls.dtype
    assert newm.position.dtype == jnp.float64 and newm.velocity.dtype == jnp.float32
    # The velocity moves under gravity and the pressure within the step; its x part
    # stays 1e-6 m/s to float32's accuracy, so the particles move by dt v.
    np.testing.assert_allclose(ratiom[far], 1.0, atol=0.05)


def test_a_case_file_can_ask_for_mixed():
    text = open(casefile.shipped()["hydrostatic_2d.toml"]).read()
    text = text.replace('precision = "float32"', 'precision = "mixed"').replace(
        "particles = 20", "particles = 4"
    )
    sc = casefile.loads(text, source="mixed.toml").scene()
    assert sc.meta["precision"] == "mixed"
    assert sc.state.position.dtype == jnp.float64 and sc.state.velocity.dtype == jnp.float32


def test_a_mixed_scene_takes_the_equation_of_state_of_its_float64_density():
    """The pressure term p / rho^2 of a mixed scene's particles, against the float64
    value of the same densities: the Tait power of the float32-rounded densities is
    off by up to 3.2e-2 Pa on this tank (7 ulp of rho); taken in float64 and then
    rounded, p / rho^2 is off by 5.7e-5 Pa, its own last digit."""
    from jaxsph.physics import partners, pressure

    sc = hydrostatic(nx=20, model="les", precision="mixed")
    s = sc.state
    table = neighbor_table(sc.config, s, sc.walls)
    s32 = s._replace(position=s.position.astype(jnp.float32))
    got = np.asarray(partners(sc.config, s32, sc.walls, table).pr_a, np.float64)
    rho = np.asarray(s.density, np.float64)
    want = np.asarray(pressure(sc.config, jnp.asarray(rho))) / rho**2
    err_pa = np.max(np.abs(got - want) * rho**2)
    p_max = float(np.max(want * rho**2))
    assert p_max > 1000.0  # the bed of a 0.146 m deep tank
    assert err_pa < 2e-3, err_pa
