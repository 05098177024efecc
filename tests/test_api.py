"""The public API: what ``jaxsph`` and ``calibrate`` export, the reader of a run's
file, and overflow flags that print their names."""

import json
import subprocess
import sys

import h5py
import numpy as np
import pytest

import jaxsph
from jaxsph.cli import main
from jaxsph.neighbors import NEIGHBOR_OVERFLOW, SKIN_EXCEEDED, Overflow


def test_jaxsph_exports_what_a_user_needs_and_does_not_import_calibrate():
    for name in ("dam_break", "hydrostatic", "Scene", "SCENES", "simulate", "read", "Run",
                 "RunResult", "SimulationError", "shard", "Writer", "Config", "Params",
                 "Physics", "State", "preset", "Overflow", "rollout", "advance"):  # fmt: skip
        assert name in jaxsph.__all__ and hasattr(jaxsph, name), name
    code = "import sys, jaxsph; print(any(m.split('.')[0] == 'calibrate' for m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "False"


def test_calibrate_exports_the_fit_functions():
    import calibrate

    for name in ("Problem", "load", "fit", "profile", "gradcheck"):
        assert callable(getattr(calibrate, name)), name


def test_overflow_flags_print_their_names():
    assert NEIGHBOR_OVERFLOW is Overflow.NEIGHBOR
    assert str(Overflow(6)) == "NEIGHBOR_OVERFLOW|SKIN_EXCEEDED"
    assert f"{NEIGHBOR_OVERFLOW | SKIN_EXCEEDED}" == "NEIGHBOR_OVERFLOW|SKIN_EXCEEDED"
    assert str(Overflow(0)) == "none"
    from jaxsph.driver import adapt

    config = jaxsph.dam_break(nx=4).config
    grown, what = adapt(config, int(Overflow.NEIGHBOR))
    assert grown.k_cap > config.k_cap and what.startswith("NEIGHBOR_OVERFLOW: ")


def test_clumping_stops_the_run_and_names_the_remedy_only_where_one_is_known():
    """A cell capacity grown past MAX_CROWDING times what water at rest needs stops the
    run. With XSPH under the paper's step or continuity the line names the presets'
    step and continuity, which carried the clumping runs of docs/stability.md through;
    in the `xsph` model, which damps nothing at the particle scale, it names the
    artificial viscosity that carried its dam break to 10 s; with the `les` preset, or
    without XSPH (`sph`), it names neither."""
    from jaxsph.driver import SimulationError, adapt
    from jaxsph.state import PAPER_SCHEME

    scheme_hint, damping_hint = "--integrator verlet --continuity xsph", "artificial viscosity"
    for model, overrides, hints in (
        ("les", PAPER_SCHEME, (True, False)),
        ("xsph", PAPER_SCHEME, (True, False)),
        ("les", {}, (False, False)),
        ("xsph", {}, (False, True)),
        ("xsph", {"artificial": True}, (False, False)),
        ("sph", {}, (False, False)),
    ):
        config = jaxsph.dam_break(nx=4, model=model, physics_overrides=overrides).config
        crowded = config.replace(cell_cap=10**4)
        with pytest.raises(SimulationError, match="particles are clumping") as e:
            adapt(crowded, int(Overflow.CELL))
        assert (scheme_hint in str(e.value), damping_hint in str(e.value)) == hints


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("api") / "run.h5"
    rc = main(["run", "dam-break", "--nx", "4", "--t-end", "0.02", "--save-every", "0.01",
               "--out", str(out), "--no-progress"])  # fmt: skip
    assert rc == 0
    return jaxsph.read(str(out))


def test_read_returns_the_run_as_written(tiny_run):
    r = tiny_run
    a = r.attrs
    n_fluid, n = a["n_fluid"], a["n_fluid"] + a["n_wall"]
    assert a["scene"] == "dam-break" and a["dim"] == 2 and r.n_fluid == n_fluid == 32  # 4 x 8
    np.testing.assert_allclose(r.t, [0.0, 0.01, 0.02], atol=1e-12)
    assert r.position.shape == (3, n, 2) and r.density.shape == (3, n)
    assert r.position.dtype == np.float32  # the run's precision
    assert r.fluid("position").shape == (3, n_fluid, 2)
    np.testing.assert_array_equal(r.step * a["dt"], r.t)
    # At rest the column is hydrostatic: p = rho0 g (H0 - y) at the fluid particles.
    y = r.fluid("position")[0, :, 1]
    p_exact = a["rho0"] * a["g"] * (a["H0"] - y)
    assert np.abs(r.fluid("pressure")[0] - p_exact).max() < 1e-3 * a["rho0"] * a["g"] * a["H0"]
    # The front starts at the column width and moves out as the column collapses.
    assert r.front_x[0] == pytest.approx(a["L"]) and r.front_t[-1] == pytest.approx(0.02)
    assert np.all(np.diff(r.front_x) >= -1e-6) and r.front_x[-1] > r.front_x[0]
    assert r.frame(0.011) == 1
    with pytest.raises(ValueError, match="no frame array"):
        r.fluid("vorticity")


def test_read_of_a_missing_file_names_it(tmp_path):
    with pytest.raises(ValueError, match="cannot read"):
        jaxsph.read(str(tmp_path / "none.h5"))


def test_read_of_a_file_without_a_front_names_what_is_missing(tmp_path):
    path = tmp_path / "partial.h5"
    with h5py.File(path, "w") as f:
        f["frames/t"] = np.zeros(1)
        f["particles/kind"] = np.zeros(3, np.int8)
        f.attrs["dt"] = 1e-4
    with pytest.raises(ValueError, match=r"not a jaxsph run file \(no /front/t\)"):
        jaxsph.read(str(path))


def test_json_outputs_are_standard_json_with_null_for_what_is_not_finite(tmp_path):
    from jaxsph.io import write_json

    path = tmp_path / "x.json"
    write_json(str(path), {"a": [1.0, float("nan")], "b": (float("inf"), "s"), "c": 2})
    text = path.read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {"a": [1.0, None], "b": [None, "s"], "c": 2}
