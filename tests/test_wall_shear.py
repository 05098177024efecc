"""Physics.wall_shear: the eddy viscosity's velocity gradient sees the tank faces as
no-slip walls. A linear shear u = (G y, 0) over the bed is the field that a wall at
rest at y = 0 continues across the face; with no-slip mirror ghosts the bed row gets
the interior's nu_t, with the slip mirror (the default) less than half of it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsph import integrate
from jaxsph.cli import main
from jaxsph.physics import eddy_viscosity_field
from jaxsph.scenes import dam_break

G = 10.0  # 1/s


def bed_and_interior_nu_t(wall_shear: bool):
    jax.config.update("jax_enable_x64", True)
    sc = dam_break(nx=10, precision="float64", physics_overrides={"wall_shear": wall_shear})
    c, L = sc.config, sc.meta["L"]
    x = np.asarray(sc.state.position)
    v = np.zeros_like(x)
    v[:, 0] = G * x[:, 1]
    state = sc.state._replace(velocity=jnp.asarray(v))
    table = integrate._table(c, state, sc.walls)
    nu_t = np.asarray(eddy_viscosity_field(c, sc.params, state, sc.walls, table))
    exact = (sc.params.cs * sc.params.delta_h * c.h) ** 2 * G  # |S| = G for simple shear
    away_x = (x[:, 0] > 3 * c.h) & (x[:, 0] < L - 3 * c.h)
    bed = away_x & (x[:, 1] < c.dx)
    interior = away_x & (x[:, 1] > 3 * c.h) & (x[:, 1] < 2 * L - 3 * c.h)
    return nu_t[bed] / exact, nu_t[interior] / exact


def test_no_slip_gradient_sees_the_bed_shear():
    bed, interior = bed_and_interior_nu_t(True)
    assert interior == pytest.approx(1.0, abs=0.02)  # linear: SPH's gradient exact to 1 %
    assert bed == pytest.approx(1.0, abs=0.02)
    bed_slip, interior_slip = bed_and_interior_nu_t(False)
    np.testing.assert_allclose(interior_slip, interior, rtol=1e-12)  # only the faces differ
    assert np.all(bed_slip < 0.6)


def test_wall_shear_needs_les_and_mirror_walls(tmp_path, capsys):
    out = str(tmp_path / "x.h5")
    for extra in (["--model", "sph"], ["--walls", "particles"]):
        assert main(["run", "dam-break", "--wall-shear", *extra, "--out", out]) == 2
        err = capsys.readouterr().err.strip()
        assert "--wall-shear" in err and "\n" not in err
