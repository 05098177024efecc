"""Gauges read the known state of still water, and a run writes their series.

Measured on the shipped still tank at 10 particles across its depth H0 = 0.146 m
(`les`, float64): at the start the bed gauge reads 1432.2 Pa against rho0 g H0 =
1432.3 Pa (1340.2 Pa, 6.4 % low, without the ghosts), the half-depth gauges 716.1 Pa
and the height gauge 0.14601 m. From 0.1 to 0.3 s the bed gauge stays within 1422-1437
Pa, the half-depth ones within 708-717 Pa and the height within 1e-5 m of H0.
"""

import dataclasses

import h5py
import numpy as np
import pytest
from conftest import run_shipped_case

import jaxsph
from jaxsph import casefile, gauges
from jaxsph.cli import main
from jaxsph.driver import simulate

RHO_G = 1000.0 * 9.81
H0 = 0.146


def _still_tank(particles: int = 10):
    text = open(casefile.shipped()["hydrostatic_2d.toml"]).read()
    text = text.replace("particles = 20", f"particles = {particles}")
    text = text.replace('precision = "float32"', 'precision = "float64"')
    return casefile.loads(text, source="still.toml")


def test_gauges_read_the_hydrostatic_start():
    scene = _still_tank().scene()
    v = dict(zip([g.name for g in scene.gauges],
                 np.asarray(gauges.evaluate(scene.config, scene.state, gauges=scene.gauges)),
                 strict=True))  # fmt: skip
    # The ghosts below the bed and behind the wall complete the kernel there, so a gauge
    # on a face reads the face's load: without them the bed gauge reads the pressure
    # at the centroid of half a kernel above the bed (6.4 % low here).
    assert v["bed"] == pytest.approx(RHO_G * H0, rel=0.005)
    assert v["middle"] == pytest.approx(RHO_G * H0 / 2, rel=0.005)
    assert v["wall"] == pytest.approx(RHO_G * H0 / 2, rel=0.005)
    assert abs(v["depth"] - H0) < 0.2 * scene.config.dx


def test_still_tank_gauges_read_the_depth_and_its_pressure():
    scene = _still_tank().scene()
    res = simulate(scene, t_end=0.3, save_every=0.1)
    late = res.front_t > 0.1
    dx = scene.config.dx
    for name, expected in (("bed", RHO_G * H0), ("middle", RHO_G * H0 / 2),
                           ("wall", RHO_G * H0 / 2)):  # fmt: skip
        p = res.gauges[name][late]
        assert np.all(np.abs(p / expected - 1.0) < 0.03), (name, p.min(), p.max())
    h = res.gauges["depth"][late]
    assert np.all(np.abs(h - H0) < dx), (h.min(), h.max())


def test_a_dry_gauge_and_a_gauge_above_the_water():
    scene = _still_tank(6).scene()
    dry = gauges.Pressure(name="air", position=(0.146, 0.4))
    above = gauges.Height(name="shelf", position=(0.146, 0.3))
    v = gauges.evaluate(scene.config, scene.state, gauges=scene.with_gauges(dry, above).gauges)
    np.testing.assert_array_equal(np.asarray(v), [0.0, 0.0])


def test_front_gauges_read_the_column_faces_at_rest():
    scene = jaxsph.dam_break(nx=6, precision="float64")
    L = scene.meta["L"]
    fronts = scene.with_gauges(
        gauges.Front(name="soft"),
        gauges.Front(name="max", definition="max"),
        gauges.Front(name="back", direction=-1, definition="max"),
        gauges.Front(name="top", axis=1, definition="quantile", count=6),
    ).gauges
    v = np.asarray(gauges.evaluate(scene.config, scene.state, gauges=fronts))
    # The soft maximum at tau = dx / 2 weighs the k-th column behind the face by e^-2k,
    # and so lies dx sum k e^-2k / sum e^-2k behind it (over the column's 6 columns;
    # dx e^-2 / (1 - e^-2) for many: jaxsph.observables).
    w = np.exp(-2.0 * np.arange(6))
    lag = scene.config.dx * np.sum(np.arange(6) * w) / np.sum(w)
    np.testing.assert_allclose(v, [L - lag, L, 0.0, 2 * L], atol=1e-12)


def test_gauges_are_checked_against_the_scene():
    scene = jaxsph.dam_break(nx=6)
    for bad, needle in (
        ((gauges.Pressure(name="a/b", position=(0.1, 0.1)),), "use letters"),
        ((gauges.Pressure(name="p", position=(0.1, 0.1, 0.0)),), "2 coordinates"),
        ((gauges.Front(name="f", axis=2),), "axis 0 to 1"),
        ((gauges.Front(name="f"), gauges.Front(name="f")), "used twice"),
    ):
        with pytest.raises(ValueError, match=needle):
            scene.with_gauges(*bad)


def test_run_writes_each_gauge_series(tmp_path, capsys):
    _, out, _ = run_shipped_case(tmp_path, "hydrostatic_2d.toml", particles=6, t_end=0.04)
    assert "gauges at t 0.04 s: bed " in capsys.readouterr().out
    with h5py.File(out) as f:
        front_t = f["front/t"][:]
        assert sorted(f["gauges"]) == ["bed", "depth", "middle", "wall"]
        g = f["gauges/bed"]
        assert g.attrs["kind"] == "pressure"
        np.testing.assert_allclose(g.attrs["position"], [0.146, 0.0])
        np.testing.assert_array_equal(g["t"][:], front_t)
        assert g["value"].shape == front_t.shape
        assert f["gauges/depth"].attrs["kind"] == "height"
    run = jaxsph.read(str(out))
    assert run.gauges["depth"].kind == "height"
    assert abs(run.gauges["depth"].value[-1] - H0) < 0.146 / 6
    assert dataclasses.is_dataclass(run.gauges["bed"])
    # Killed before the last frame's time was written: resume drops the gauge samples
    # after the last complete frame and computes them again.
    with h5py.File(out, "r+") as f:
        f["frames/t"].resize(2, axis=0)
        for k in ("gauges/bed/t", "gauges/bed/value"):
            f[k].resize(f[k].shape[0] + 1, axis=0)
            f[k][-1] = 99.0
    assert main(["run", "--resume", str(out), "--no-progress"]) == 0
    again = jaxsph.read(str(out))
    for name, g in run.gauges.items():
        np.testing.assert_array_equal(again.gauges[name].t, g.t)
        np.testing.assert_array_equal(again.gauges[name].value, g.value)
    # jaxsph gauges: the table, the CSV columns (the bed reads rho0 g H0) and the figure.
    csv, png = tmp_path / "g.csv", tmp_path / "g.png"
    capsys.readouterr()
    assert main(["gauges", str(out), "--csv", str(csv), "--plot", str(png)]) == 0
    table = capsys.readouterr().out
    assert "bed      pressure" in table and png.stat().st_size > 10_000
    cols = np.genfromtxt(csv, delimiter=",", names=True)
    assert cols.dtype.names == ("t_s", "bed_Pa", "depth_m", "middle_Pa", "wall_Pa")
    np.testing.assert_allclose(cols["t_s"], run.gauges["bed"].t, rtol=1e-6)
    assert cols["bed_Pa"][-1] == pytest.approx(1000.0 * 9.81 * H0, rel=0.03)


def test_gauges_command_refuses_a_file_without_gauges(tmp_path, capsys):
    out = tmp_path / "plain.h5"
    assert main(["run", "hydrostatic", "--nx", "4", "--t-end", "0.02", "--out", str(out),
                 "--no-progress"]) == 0  # fmt: skip
    capsys.readouterr()
    assert main(["gauges", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "has no gauges" in err[0]


def test_a_gauge_by_an_obstacle_reads_the_offsets_of_the_config_it_is_evaluated_with():
    """A pressure gauge on a box takes the box particles' densities (Physics.obstacle
    'summation': c_s + m sum W) from the config it is evaluated with, so a gauge
    declared before the offsets change (as ``packing.settle`` changes them) reads as
    one declared after: 1 kg/m^3 more on every c_s raises it by the same amount."""
    L = 0.146
    scene = jaxsph.hydrostatic(nx=10, precision="float64", obstacles=[((0.8, 0.0), (0.4, 0.5))])
    top = gauges.Pressure(name="top", position=(1.0 * L, 0.5 * L))
    before = scene.with_gauges(top)
    c = scene.config
    shifted = dataclasses.replace(scene, config=c.replace(
        solid_offset=tuple(v + 1.0 for v in c.solid_offset)))  # fmt: skip
    after = shifted.with_gauges(top)

    def read(sc, gs):
        return float(gauges.evaluate(sc.config, sc.state, gauges=gs.gauges)[0])

    p0, p1 = read(scene, before), read(shifted, before)
    assert before.gauges[0].solid_index and p1 > p0 + 1.0
    assert p1 == pytest.approx(read(shifted, after), rel=1e-12)
