"""calibrate eddy: the eddy viscosity a C_S makes over a run, and the constant viscosity
beside it."""

import json
import types

import jax
import numpy as np
import pytest

from calibrate import eddy
from calibrate.cli import main
from jaxsph.scenes import dam_break

G = 10.0  # 1/s


def test_the_statistics_of_a_uniform_shear_give_smagorinskys_nu_t():
    """u = (G y, 0) has |S| = G, so nu_t = (C_S 4h)^2 G wherever the kernel sum is
    whole: in the interior and, with the no-slip gradient, on the bed. Only the
    particles within 2h of a free surface fall short, so the upper percentile is exact;
    the frame at rest is left out of the time means."""
    jax.config.update("jax_enable_x64", True)
    sc = dam_break(nx=10, precision="float64", params={"cs": 0.2})
    # The column moved to the middle of the tank, clear of the side walls, where the
    # shear would meet the mirror: only the bed is a wall, and u = 0 there.
    x = np.asarray(sc.state.position) + np.array([1.5 * sc.meta["L"], 0.0])
    v = np.zeros_like(x)
    v[:, 0] = G * x[:, 1]
    frame = dict(position=x, velocity=v, density=np.asarray(sc.state.density))
    rest = dict(frame, velocity=np.zeros_like(v))
    run = types.SimpleNamespace(scene=sc, frames=[dict(rest, t=0.0), dict(frame, t=0.01)])
    hist = eddy.nu_t_history(run)
    exact = (0.2 * 4.0 * sc.config.h) ** 2 * G
    assert eddy.smagorinsky_length(sc) == pytest.approx(0.2 * 4.0 * sc.config.h, rel=1e-12)
    assert [hist[k][0] for k in eddy.STATISTICS] == [0.0] * 4
    for k in ("median", "p90", "max"):
        assert hist[k][1] == pytest.approx(exact, rel=0.02), k
    assert 0.8 * exact < hist["mean"][1] < exact  # the surface particles see part of a kernel
    means = eddy.time_means(hist)
    assert means == {k: hist[k][1] for k in eddy.STATISTICS}
    sc_xsph = dam_break(nx=10, precision="float64", model="xsph")
    with pytest.raises(ValueError, match="no eddy viscosity"):
        eddy.nu_t_history(types.SimpleNamespace(scene=sc_xsph, frames=[]))


def test_a_constant_viscosity_equal_to_the_molecular_one_is_les_at_c_s_zero(tmp_path, capsys):
    """At C_S = 0 nu_t vanishes and the les equations are xsph's: each member's
    constant-viscosity run at the molecular viscosity must then give its les front,
    while the members' jittered lattices give fronts of their own."""
    path = tmp_path / "eddy.json"
    assert main(["eddy", "--nx", "4", "--cs", "0", "--nu", "1e-6", "--save-every", "0.05",
                 "--members", "2", "--json", str(path)]) == 0  # fmt: skip
    out = json.loads(path.read_text())
    assert out["smagorinsky_length_m"] == 0.0 and out["members"] == 2
    assert max(out["history"]["max"]) == 0.0
    (const,) = out["constant"]
    assert max(const["rms_vs_les"]["members"]) < 1e-6
    assert max(const["max_vs_les"]["members"]) < 1e-6
    np.testing.assert_allclose(const["rms"]["members"], out["front"]["rms"]["members"],
                               atol=1e-6)  # fmt: skip
    assert out["front"]["z_end"]["sd"] > 0  # two realisations, not one run twice
    assert out["history"]["t"][-1] >= 0.267  # the run covers the data window
    printed = capsys.readouterr().out
    assert "C_S Delta = 0 cm" in printed and "xsph at nu 1e-06 m^2/s" in printed


def test_a_dt_above_a_constant_viscosity_runs_limit_is_refused_before_any_run(capsys):
    """The viscous step limit falls as nu grows: --dt is checked against every run's
    limit before the first one starts."""
    assert main(["eddy", "--nu", "1e-3,1", "--dt", "1e-4"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "above the stability limit" in err[0]
    assert err[0].endswith("of the xsph run at nu 1")
