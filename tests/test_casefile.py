"""Case files: the shipped files build the built-in scenes, particle for particle; a
run from a file keeps the file's text; `jaxsph scenes` lists the shipped files.

The bad files are in the catalogue of tests/test_bad_inputs.py.
"""

import pathlib

import numpy as np
import pytest
from conftest import run_shipped_case

import jaxsph
from jaxsph import casefile, gauges
from jaxsph.cli import main
from jaxsph.driver import simulate
from jaxsph.scenes import dam_break, hydrostatic


def _same_scene(a, b):
    """The two scenes have the same particles, masses, walls, Config and Params."""
    assert a.config == b.config
    assert a.config.mass == b.config.mass
    np.testing.assert_array_equal(a.state.position, b.state.position)
    np.testing.assert_array_equal(a.state.velocity, b.state.velocity)
    np.testing.assert_array_equal(a.state.density, b.state.density)
    np.testing.assert_array_equal(a.walls, b.walls)
    assert a.params.as_dict() == b.params.as_dict()
    for k in ("scene", "model", "L", "H0", "tank_length", "tank_height", "tank_width", "nx"):
        assert a.meta[k] == b.meta[k], k


def _shipped(name: str, **edits) -> casefile.Case:
    """A shipped case with lines replaced: edits maps a line's start to its new text."""
    text = open(casefile.shipped()[name]).read()
    lines = text.splitlines()
    for start, new in edits.items():
        hits = [i for i, line in enumerate(lines) if line.startswith(start)]
        assert len(hits) == 1, start
        lines[hits[0]] = new
    return casefile.loads("\n".join(lines), source=name)


@pytest.mark.parametrize(
    "name,build",
    [
        ("dam_break_2d.toml", lambda: dam_break(nx=20)),
        ("dam_break_3d.toml", lambda: dam_break(dim=3, nx=20)),
        ("hydrostatic_2d.toml", lambda: hydrostatic(nx=20)),
    ],
)
def test_shipped_file_builds_the_builtin_scene(name, build):
    case = casefile.load(name)
    scene = case.scene()
    _same_scene(scene, build())
    assert scene.meta["case_toml"] == open(casefile.shipped()[name]).read()


def test_martin_moyce_file_is_the_calibrations_scene_with_a_column_gauge():
    """martin_moyce_n2_2d.toml builds the scene of ``calibrate fit --data
    martin-moyce-1952-n2`` (nx 10, float64) to rounding, plus the gauge: the file's
    lengths (4a = 0.2286 m) and the builder's (4 * 0.05715) differ in the last bit."""
    scene = casefile.load("martin_moyce_n2_2d.toml").scene()
    base = dam_break(nx=10, column_width=0.05715, precision="float64")
    assert scene.meta["scene"] == "martin-moyce-n2"
    c, b = scene.config, base.config
    assert (c.dim, c.n_fluid, c.n_wall, c.dt, c.rebuild_every) == (
        b.dim, b.n_fluid, b.n_wall, b.dt, b.rebuild_every)  # fmt: skip
    for k in ("dx", "h", "mass", "c0"):
        assert getattr(c, k) == pytest.approx(getattr(b, k), rel=1e-14), k
    np.testing.assert_allclose(scene.state.position, base.state.position, rtol=0, atol=1e-15)
    np.testing.assert_allclose(scene.state.density, base.state.density, rtol=1e-14)
    np.testing.assert_allclose(scene.walls, base.walls, rtol=0, atol=1e-15)
    assert scene.params.as_dict() == base.params.as_dict()
    (column,) = scene.gauges
    assert column.kind == "height" and column.name == "column"
    assert column.position == (0.0, 0.0)


def test_dam_break_file_runs_the_same_front():
    case = _shipped("dam_break_2d.toml", **{"particles =": "particles = 6"})
    a = simulate(case.scene(), t_end=0.04, save_every=0.02)
    b = simulate(dam_break(nx=6), t_end=0.04, save_every=0.02)
    np.testing.assert_array_equal(a.front_t, b.front_t)
    np.testing.assert_array_equal(a.front_x, b.front_x)
    assert a.front_x[-1] > a.front_x[0]  # the column has started to collapse


def test_two_blocks_start_hydrostatic_under_their_own_surfaces():
    """A column and a shallower layer downstream: each block's pressure is
    rho0 g (its top - y), not the deeper block's."""
    text = open(casefile.shipped()["dam_break_2d.toml"]).read()
    text = text.replace("particles = 20", "particles = 6") + (
        "\n[[fluid]]\nposition = [0.292, 0.0]\nsize = [0.292, 0.073]\n"
    )
    scene = casefile.loads(text, source="two.toml").scene()
    x = np.asarray(scene.state.position)
    p = np.asarray(jaxsph.pressure(scene.config, scene.state.density))
    column, layer = x[:, 0] < 0.146, x[:, 0] > 0.292
    assert column.sum() == 6 * 12 and layer.sum() == 12 * 3
    rho_g = 1000.0 * 9.81
    np.testing.assert_allclose(p[column], rho_g * (0.292 - x[column, 1]), rtol=2e-3)
    np.testing.assert_allclose(p[layer], rho_g * (0.073 - x[layer, 1]), rtol=2e-3)


def test_slip_face_has_no_wall_particles():
    case = _shipped(
        "hydrostatic_2d.toml", **{"height =": 'height = 0.584\nfaces = { right = "slip" }'}
    )
    scene = case.scene()
    walls = np.asarray(scene.walls)
    behind = walls[:, 0] > 0.292
    assert behind.any() and walls[behind, 1].max() < 0.0  # the bed's end, no wall above it
    assert (0, 0.292, -1) in scene.config.planes and (0, 0.292, -1) not in scene.config.no_slip


def test_run_from_a_case_file_stores_its_text(tmp_path, capsys):
    case, out, src = run_shipped_case(tmp_path, "dam_break_2d.toml", particles=6, t_end=0.02)
    assert "scene dam-break" in capsys.readouterr().out
    run = jaxsph.read(str(out))
    assert run.case_toml == src
    assert run.attrs["t_end"] == pytest.approx(0.02) and run.n_frames == 2
    # A resumed run is set up from the stored text, not from the file (gone now).
    case.unlink()
    assert main(["run", "--resume", str(out), "--no-progress"]) == 0
    assert jaxsph.read(str(out)).n_frames == 2


def test_command_line_options_the_file_sets_are_refused(tmp_path, capsys):
    out = tmp_path / "run.h5"
    assert main(["run", "dam_break_2d.toml", "--nx", "6", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "--nx: the case file dam_break_2d.toml sets" in err and "\n" not in err
    assert not out.exists()


def test_dt_above_the_limit_is_refused(capsys, tmp_path):
    src = open(casefile.shipped()["dam_break_2d.toml"]).read()
    case = tmp_path / "case.toml"
    case.write_text(src.replace("particles = 20", "particles = 6") + "dt = 0.01\n")
    out = tmp_path / "run.h5"
    assert main(["run", str(case), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "time.dt: 0.01 s is above the stability limit" in err and "\n" not in err
    assert not out.exists()


def test_scenes_lists_the_shipped_files(capsys):
    assert main(["scenes"]) == 0
    text = capsys.readouterr().out
    for name in ("dam_break_2d.toml", "dam_break_3d.toml", "hydrostatic_2d.toml"):
        assert f"{name}: " in text


def test_docs_worked_example_is_the_shipped_file():
    docs = (pathlib.Path(__file__).parents[1] / "docs" / "scenes.md").read_text()
    example = docs.split("## Worked example", 1)[1]
    block = example.split("```toml\n", 1)[1].split("```", 1)[0]
    assert block == open(casefile.shipped()["martin_moyce_square_2d.toml"]).read()


@pytest.mark.slow
def test_square_column_file_starts_as_described():
    case = _shipped("martin_moyce_square_2d.toml", **{"particles =": "particles = 6"})
    scene = case.scene()
    a, dx = 0.05715, scene.config.dx
    assert scene.config.n_fluid == 36 and dx == pytest.approx(a / 6)
    assert scene.meta["tank_length"] == pytest.approx(8 * a)
    v = dict(zip([g.name for g in scene.gauges],
                 np.asarray(gauges.evaluate(scene.config, scene.state, gauges=scene.gauges)),
                 strict=True))  # fmt: skip
    assert abs(v["column"] - a) < 0.2 * dx  # the column's height at the left wall
    assert v["toe"] == 0.0  # dry until the surge arrives
    assert a - 0.2 * dx < v["front"] < a


@pytest.mark.slow
def test_square_column_surge_stays_behind_ritters_front():
    """The shipped square column (10 particles across a) run to t = 0.2 s (T = t
    sqrt(2 g / a) = 3.7): its front leaves x = a and never outruns Ritter's ideal
    dam-break front over a dry bed, x = a + 2 sqrt(g a) t, an upper bound for a real
    or a viscous collapse; the column at the left wall falls. Measured: the front at
    x = 3.06 a at 0.2 s, against Ritter's 6.2 a (the early acceleration is not in
    Ritter's solution)."""
    case = _shipped("martin_moyce_square_2d.toml", **{"particles =": "particles = 10",
                                                       "t_end =": "t_end = 0.2"})  # fmt: skip
    scene = case.scene()
    res = simulate(scene, t_end=0.2, save_every=0.02)
    a, dx = 0.05715, scene.config.dx
    t, front = np.asarray(res.front_t), np.asarray(res.gauges["front"])
    ritter = a + 2.0 * np.sqrt(9.81 * a) * t
    assert np.all(front <= ritter + 0.5 * dx), np.c_[t, front, ritter]
    assert front[-1] > 2.0 * a  # it surges beyond the column's own width
    column = np.asarray(res.gauges["column"])
    assert column[-1] < 0.7 * a < column[0]


def test_the_integrator_is_a_physics_key():
    """[model.physics] integrator = 'pc' builds the scene of dam_break(...,
    physics_overrides={'integrator': 'pc'}), the paper's step; the `les` preset's own is
    'verlet'."""
    assert casefile.load("dam_break_2d.toml").scene().config.physics.integrator == "verlet"
    case = _shipped(
        "dam_break_2d.toml", **{'name = "les"': 'name = "les"\nphysics = { integrator = "pc" }'}
    )
    scene = case.scene()
    assert (
        scene.config.physics
        == dam_break(nx=20, physics_overrides=dict(integrator="pc")).config.physics
    )
