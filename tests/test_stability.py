"""Still water stays still: the hard-case matrix's bars, on its smallest case.

The lattice of a tank at rest is not a stable arrangement of the inviscid equations:
under the hydrostatic load it rearranges into particle-scale motion (docs/stability.md).
``stabilise=True`` adds a small artificial viscosity and density diffusion to the
`xsph` and `les` presets (jaxsph.state.STABILISERS); the paper's exact model, the
default, does not stay at rest. The full matrix is ``python -m jaxsph.stability``.
"""

import json
import os

import numpy as np
import pytest

from jaxsph.scenes import dam_break, hydrostatic
from jaxsph.stability import (
    P_BAR,
    V_BAR,
    bed_pressure_fit,
    flat_ratio,
    kernel_moments,
    load_ratio,
    run_case,
    tait_energy,
)
from jaxsph.state import PAPER_SCHEME


def test_tait_energy_is_the_work_of_the_pressure():
    """de/drho = p / rho^2 (the elastic energy per unit mass of the Tait EOS), e(rho0) = 0."""
    from jaxsph.physics import pressure

    c = hydrostatic(nx=4, precision="float32").config
    rho = np.linspace(990.0, 1010.0, 9)
    h = 1e-3
    de = (tait_energy(c, rho + h) - tait_energy(c, rho - h)) / (2 * h)
    p = np.asarray(pressure(c, rho.astype(np.float64)), float)
    np.testing.assert_allclose(de, p / rho**2, rtol=1e-6, atol=1e-9)
    assert tait_energy(c, np.asarray([c.rho0]))[0] == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("dim", [2, 3])
def test_flat_ratio_is_one_for_a_full_bed_and_four_for_the_column(dim):
    """A tank filled to an even depth lies flat (1); the dam-break column, 2L high on a
    bed 4L long, has its mean height L over the flat L / 4 (4)."""
    for build, want in ((hydrostatic, 1.0), (dam_break, 4.0)):
        sc = build(nx=4, dim=dim)
        frame = {"position": np.asarray(sc.state.position)}
        assert flat_ratio(sc.config, sc.meta, frame) == pytest.approx(want, rel=1e-6)


def test_the_bed_pressure_fit_reads_the_hydrostatic_lattice_and_its_error_is_the_spread():
    """On the still tank's lattice the densities are hydrostatic, p = rho0 g (H0 - y), so
    the fit reads 1 at the bed and a slope of 1, with no error. With a pressure noise of
    sd rho0 g dx added (the scatter of a settled packing at nx = 10), the standard error
    the fit reports is the spread of its bed pressure over 400 such noises."""
    from jaxsph.physics import pressure

    sc = hydrostatic(nx=10, precision="float64")
    c, m = sc.config, sc.meta
    x, rho = np.asarray(sc.state.position), np.asarray(sc.state.density)
    fit = dict(H0=m["H0"], length=m["tank_length"])
    p_bed, se, slope = bed_pressure_fit(c, {"position": x, "density": rho}, **fit)
    assert (p_bed, slope) == (pytest.approx(1.0, abs=1e-9), pytest.approx(1.0, abs=1e-9))
    assert se < 1e-9
    p = np.asarray(pressure(c, rho), float)
    rng = np.random.default_rng(0)
    got = []
    for _ in range(400):
        noisy = p + rng.normal(0.0, c.rho0 * c.g * c.dx, p.shape)
        dens = c.rho0 * (1.0 + noisy / c.B) ** (1.0 / c.gamma)
        got.append(bed_pressure_fit(c, {"position": x, "density": dens}, **fit))
    beds, ses = np.asarray(got)[:, 0], np.asarray(got)[:, 1]
    assert np.mean(beds) == pytest.approx(1.0, abs=3 * np.std(beds) / np.sqrt(400))
    assert np.std(beds, ddof=1) == pytest.approx(np.mean(ses), rel=0.1)


@pytest.mark.parametrize("dim", [2, 3])
def test_the_load_ratio_is_one_on_the_hydrostatic_lattice_and_follows_the_pressure(dim):
    """On the still tank's lattice each row's pressure, rho0 g (H0 - y), is the weight of
    the rows above it and half its own per unit bed area: the ratio reads 1. With every
    pressure 2 % higher it reads 1.02."""
    from jaxsph.physics import pressure

    sc = hydrostatic(nx=10, dim=dim, precision="float64")
    c, m = sc.config, sc.meta
    x, rho = np.asarray(sc.state.position), np.asarray(sc.state.density)
    assert load_ratio(c, m, {"position": x, "density": rho}) == pytest.approx(1.0, abs=1e-9)
    p = 1.02 * np.asarray(pressure(c, rho), float)
    dens = c.rho0 * (1.0 + p / c.B) ** (1.0 / c.gamma)
    assert load_ratio(c, m, {"position": x, "density": dens}) == pytest.approx(1.02, abs=1e-9)


def test_the_kernel_moments_read_a_lattice_a_squeeze_and_a_grading():
    """kernel_moments against what the continuum gives them, within the error of the
    lattice sums at h = 1.3 dx. On the still tank's square lattice the kernel sum has
    no gradient (A_y = 0 by symmetry) and M_yy is the lattice sum of the continuum's 1
    (1.008). Squeezed in height by s = 0.98 at the same volumes, the particles are 1/s
    as many per area: M_yy grows by 1/s and the force balance asks a slope s times
    smaller (both 1.0023 times the continuum's). Graded, the rows at y = y0 (1 + b y0 /
    H0) with y0 the lattice's, the particles' number per area times V_a falls as 1 / (1
    + 2 b y0 / H0), so H0 A_y = -2 b / (1 + 2 b y0 / H0)^3: the sum reads 1.09 times
    that at b = 0.02, the lattice quadrature of the kernel's second derivative."""
    sc = hydrostatic(nx=20, precision="float64")
    c, m = sc.config, sc.meta
    x, rho = np.asarray(sc.state.position), np.asarray(sc.state.density)
    H0, length = m["H0"], m["tank_length"]

    def moments(y):
        frame = {"position": np.stack([x[:, 0], y], 1), "density": rho}
        return kernel_moments(c, sc.walls, frame, H0=H0, length=length)

    m_yy, a_y, slope = moments(x[:, 1])
    assert m_yy == pytest.approx(1.0, abs=0.01) and abs(a_y) < 1e-9
    assert slope == pytest.approx(np.mean(rho / c.rho0) / m_yy, rel=1e-4)
    s = 0.98
    m2, a2, slope2 = moments(s * x[:, 1])
    assert m2 / m_yy == pytest.approx(1 / s, rel=3e-3) and abs(a2) < 1e-9
    assert slope2 / slope == pytest.approx(s, rel=3e-3)
    b = 0.02
    y = x[:, 1] * (1 + b * x[:, 1] / H0)
    inner = (np.abs(x[:, 0] - 0.5 * length) < 0.25 * length) & (y > 2 * c.h)
    inner &= y < y.max() - 2 * c.h
    want = np.mean(-2 * b / (1 + 2 * b * x[inner, 1] / H0) ** 3)
    assert moments(y)[1] == pytest.approx(want, rel=0.12)


@pytest.mark.slow
def test_the_stabilisers_keep_a_tank_at_rest_for_3_s():
    """nx = 20, float32, the paper's step and continuity: the paper's model leaves rest
    within 1 s here; with the stabilisers the same tank stayed below 1.3e-4 sqrt(g H0)
    to 4 s (it leaves the bar at 9.3 s: docs/stability.md). With the presets' `verlet`
    and `xsph` it does not: 0.019 at 3 s."""
    row = run_case(dict(kind="still", dim=2, nx=20, model="les", precision="float32",
                        t_end=3.0, scene={"stabilise": True,
                                          "physics_overrides": PAPER_SCHEME}),
                   frame_every=0.2)  # fmt: skip
    assert row["error"] is None
    assert row["max_v"] < V_BAR, row["vmax_over_sqrt_gH0"]
    assert row["max_bed_pressure_error"] < P_BAR
    assert row["outside_max"] == 0
    assert row["passed"]


@pytest.mark.slow
def test_the_papers_les_model_leaves_rest():
    """Without the stabilisers a tank (nx = 10, the paper's step and continuity) moves at
    more than the bar within 3 s."""
    row = run_case(dict(kind="still", dim=2, nx=10, model="les", precision="float32",
                        t_end=3.0, scene={"physics_overrides": PAPER_SCHEME}),
                   frame_every=0.2)  # fmt: skip
    assert max(row["vmax_over_sqrt_gH0"]) > V_BAR


@pytest.mark.slow
def test_mixed_precision_holds_the_still_tank_that_float32_lets_go():
    """float32 `les` from a settled start (nx = 10, seed 1) leaves rest at about 6e-4
    sqrt(g H0) by 1 s (float64: 2e-7): its steps, dt v ~ 1e-9 m, are rounded into
    positions whose last digit is 3e-8 m. Precision 'mixed' (the same float32 pair sums
    over float64 positions and densities, settled in float64, rounded after the pair
    differences and the equation of state) stays below 1e-6 (docs/stability.md)."""
    case = dict(kind="still", dim=2, nx=10, model="les", precision="float32", t_end=1.0,
                scene={"settle": True, "settle_seed": 1,
                       "settle_densities": "continuity"})  # fmt: skip
    plain = run_case(case, frame_every=0.5)
    wide = run_case(dict(case, precision="mixed"), frame_every=0.5)
    assert plain["error"] is None and wide["error"] is None
    assert plain["max_v"] > 3e-4, plain["vmax_over_sqrt_gH0"]
    assert wide["max_v"] < 5e-6, wide["vmax_over_sqrt_gH0"]


@pytest.mark.slow
def test_verlet_with_xsph_continuity_holds_a_float32_tank_that_verlet_alone_lets_go():
    """float32 `les` from seed 2's settled start (nx = 10), to 10 s: the paper's step
    took it to 4.2e-2 sqrt(g H0) and 'verlet' alone to 4.6e-2; 'verlet' with the
    continuity equation taking XSPH's velocity kept it at 1.5e-3 (docs/stability.md).
    This packing's bed pressure is 5.5 % off under every scheme, so the test holds the
    velocity and the tank, not the pressure."""
    both = {"integrator": "verlet", "continuity": "xsph"}
    scene = {
        "settle": True,
        "settle_seed": 2,
        "settle_densities": "continuity",
        "physics_overrides": both,
    }
    row = run_case(dict(kind="still", dim=2, nx=10, model="les", precision="float32",
                        t_end=10.0, scene=scene))  # fmt: skip
    assert row["error"] is None
    assert row["max_v"] < V_BAR, row["vmax_over_sqrt_gH0"]
    assert row["outside_max"] == 0


def _unsettled(*args, **kwargs):
    from jaxsph.packing import SettleError

    raise SettleError("settle: the largest |dv/dt| is still 1.00e-02 m/s^2 after 9 iterations")


def test_a_start_that_does_not_settle_is_a_failed_row_and_a_run_exit_3(monkeypatch, tmp_path,
                                                                       capsys):  # fmt: skip
    """packing.settle's SettleError, and only it, is a failed row of the matrix; the
    command line says it in one line and exits with 3, writing no file."""
    from jaxsph import packing
    from jaxsph.cli import EXIT_FAILED, main

    monkeypatch.setattr(packing, "_relax", _unsettled)
    row = run_case(dict(kind="still", dim=2, nx=4, model="sph", precision="float32",
                        t_end=0.1, scene={"settle": True, "settle_seed": 7}))  # fmt: skip
    assert row["passed"] is False and "after 9 iterations" in row["error"]
    out = tmp_path / "x.h5"
    rc = main(["run", "hydrostatic", "--nx", "4", "--settle", "--settle-seed", "7",
               "--t-end", "0.1", "--out", str(out), "--no-progress"])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == EXIT_FAILED and len(err) == 1 and err[0].startswith("jaxsph: settle:")
    assert not out.exists()


def _logs_and_fails(*args, log=None, **kwargs):
    if log is not None:
        log("settle: 5000 iterations, largest |dv/dt| 1.00e-01 m/s^2")
    _unsettled()


def _settled_case() -> str:
    """The shipped still tank at 4 particles across its depth, started settled."""
    from jaxsph import casefile

    text = open(casefile.shipped()["hydrostatic_2d.toml"]).read()
    assert "particles = 20" in text and "[start]" not in text
    return text.replace("particles = 20", "particles = 4") + "\n[start]\nsettle = true\n"


@pytest.mark.parametrize("quiet", [False, True])
@pytest.mark.parametrize("source", ["options", "case file"])
def test_settle_prints_its_progress_unless_no_progress(monkeypatch, tmp_path, capsys, quiet,
                                                       source):  # fmt: skip
    """The relaxation's progress lines reach the terminal (a 3D settle takes many
    minutes), from --settle and from a case file's [start] settle alike, and
    --no-progress silences them as it does the bar."""
    from jaxsph import packing
    from jaxsph.cli import main

    monkeypatch.setattr(packing, "_CACHE", {})  # a packing settled by another test
    monkeypatch.setattr(packing, "_relax", _logs_and_fails)
    case = tmp_path / "still.toml"
    case.write_text(_settled_case())
    scene = ["hydrostatic", "--nx", "4", "--settle", "--t-end", "0.1"]
    main(["run"] + (scene if source == "options" else [str(case)])
         + ["--out", str(tmp_path / "x.h5")] + ["--no-progress"] * quiet)  # fmt: skip
    shown = "settle: 5000 iterations" in capsys.readouterr().out
    assert shown is not quiet


#: A short float64 dam break (the matrix's dam case at nx = 6), a frame every 0.02 s.
SHORT_DAM = dict(kind="dam", dim=2, nx=6, model="les", precision="float64", t_end=0.2,
                 scene={"dt": 2e-4})  # fmt: skip
FIGURES = ("t", "vmax_over_sqrt_gH0", "energy_J", "energy_largest_rise_J", "energy_drop_J",
           "kinetic_end_over_peak", "volume_end", "outside_max", "steps", "passed")  # fmt: skip


def test_a_case_cut_short_resumes_from_its_file_to_the_uninterrupted_row(tmp_path):
    """--runs: the row computed from the case's file equals the row of the run kept in
    memory; a file cut back to its fifth frame (what a kill leaves) is resumed by the
    same call to the same row within 1e-12, and a complete file is only read."""
    import h5py

    from jaxsph.stability import case_path

    ref = run_case(SHORT_DAM, frame_every=0.02)
    assert ref["error"] is None and len(ref["t"]) == 11
    first = run_case(SHORT_DAM, frame_every=0.02, runs=str(tmp_path))
    assert {k: first[k] for k in FIGURES} == {k: ref[k] for k in FIGURES}
    path = case_path(str(tmp_path), SHORT_DAM, frame_every=0.02)
    assert first["run_file"] == os.path.basename(path) and first["parts"] == 1
    with h5py.File(path, "r+") as f:
        f["frames/t"].resize(5, axis=0)
    again = run_case(SHORT_DAM, frame_every=0.02, runs=str(tmp_path))
    assert again["parts"] == 2 and again["t"] == ref["t"]
    np.testing.assert_allclose(again["vmax_over_sqrt_gH0"], ref["vmax_over_sqrt_gH0"],
                               rtol=1e-12, atol=0)  # fmt: skip
    for k in ("kinetic", "potential", "elastic"):
        np.testing.assert_allclose(again["energy_J"][k], ref["energy_J"][k], rtol=1e-12)
    assert again["steps"] == ref["steps"] and again["passed"] == ref["passed"]
    with h5py.File(path, "r") as f:
        assert len(f["frames/t"]) == 11 and f.attrs["matrix_parts"] == 2
    read = run_case(SHORT_DAM, frame_every=0.02, runs=str(tmp_path))  # adds no part
    assert read["parts"] == 2 and read["t"] == ref["t"] and read["steps"] == ref["steps"]
    assert read["wall_s"] == again["wall_s"] and read["reruns"] == again["reruns"]
    other = run_case(SHORT_DAM, frame_every=0.04, runs=str(tmp_path))
    assert other["run_file"] != first["run_file"]  # another frame interval: another file
    with h5py.File(path, "r+") as f:  # a file of another case under this case's name
        f.attrs["matrix_case"] = json.dumps(dict(SHORT_DAM, nx=8), sort_keys=True)
    refused = run_case(SHORT_DAM, frame_every=0.02, runs=str(tmp_path))
    assert refused["passed"] is False and "holds another case" in refused["error"]


def test_a_settled_case_resumes_from_its_file_without_relaxing_again(tmp_path, monkeypatch):
    """A settled still tank's later parts read the settled start from the file's first
    frame (the 3D slab's relaxation takes an hour) and reach the uninterrupted row."""
    import h5py

    from jaxsph import packing
    from jaxsph.stability import case_path

    case = dict(kind="still", dim=2, nx=4, model="les", precision="float64", t_end=0.1,
                scene={"settle": True, "settle_seed": 5})  # fmt: skip
    first = run_case(case, frame_every=0.02, runs=str(tmp_path))
    with h5py.File(case_path(str(tmp_path), case, frame_every=0.02), "r+") as f:
        f["frames/t"].resize(3, axis=0)
    monkeypatch.setattr(packing, "_CACHE", {})
    monkeypatch.setattr(packing, "_relax", _unsettled)  # a relaxation would fail the row
    again = run_case(case, frame_every=0.02, runs=str(tmp_path))
    assert again["error"] is None and again["parts"] == 2
    assert again["settled"] == first["settled"] and again["t"] == first["t"]
    np.testing.assert_allclose(again["vmax_over_sqrt_gH0"], first["vmax_over_sqrt_gH0"],
                               rtol=1e-12, atol=0)  # fmt: skip
    assert again["bed_pressure_over_rho_g_H0"] == first["bed_pressure_over_rho_g_H0"]


def test_the_matrix_refuses_a_runs_folder_that_is_a_file_and_an_empty_matrix(tmp_path, capsys):
    from jaxsph.stability import main

    bad = tmp_path / "runs"
    bad.write_text("")
    assert main(["--kinds", "dam", "--no-3d", "--runs", str(bad), "--json",
                 str(tmp_path / "s.json")]) == 2  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"stability: --runs {bad} is a file; give a folder"]
    assert main(["--kinds", "dam", "--no-3d", "--runs", str(tmp_path / "no" / "runs")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["--no-2d", "--no-3d"]) == 2
    assert capsys.readouterr().err.strip() == "stability: --no-2d and --no-3d leave no case"
    assert main(["--packings", "--nx", "10", "--no-3d"]) == 2
    assert capsys.readouterr().err.strip() == "stability: --packings needs --settle SEEDS"


def test_the_tables_at_a_glance_are_those_of_the_committed_rows(capsys):
    """docs/stability.md's tables at a glance are what `python -m jaxsph.stability
    --glance docs/stability*.json` prints from the committed rows, so a row added or
    changed without its table (or a table edited by hand) fails here."""
    import pathlib

    from jaxsph.stability import main

    docs = pathlib.Path(__file__).resolve().parents[1] / "docs"
    assert main(["--glance", *map(str, sorted(docs.glob("stability*.json")))]) == 0
    printed = capsys.readouterr().out
    text = (docs / "stability.md").read_text()
    start = text.index("The paper's step (`pc`) and continuity:\n")
    assert text[start:].startswith(printed)
    assert "not run" in printed and "**no**: v" in printed  # the table is not empty


def test_the_glance_refuses_a_missing_or_malformed_row_file(tmp_path, capsys):
    from jaxsph.stability import main

    assert main(["--glance", str(tmp_path / "none.json")]) == 2
    assert capsys.readouterr().err.startswith("stability: --glance cannot read ")
    (tmp_path / "bad.json").write_text('{"kind": "still"}')
    assert main(["--glance", str(tmp_path / "bad.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"stability: --glance needs a list of rows in {tmp_path / 'bad.json'}"]


def test_a_float32_tank_takes_its_float64_relaxation_from_a_run_file(tmp_path, monkeypatch, capsys):
    """--packing: the float64 relaxation is read from a float64 run's first frame (the
    packing is the tank's, not the model's) and no relaxation runs; the float32 tank is
    polished from it into an equilibrium of its own equations, as near rest as its own
    relaxation gets (a float32 tank relaxes from the float32-rounded lattice, so that is
    another packing of the same seed). The command line refuses, with one line, a file of
    another tank or seed and a file that is not a run."""
    from jaxsph import io, packing
    from jaxsph.stability import main

    case = dict(kind="still", dim=2, nx=4, model="les", precision="float64", t_end=0.02,
                scene={"settle": True, "settle_seed": 3})  # fmt: skip
    row = run_case(case, frame_every=0.02, runs=str(tmp_path))
    path = str(tmp_path / row["run_file"])
    x64 = io.settled_start(path).position
    own = hydrostatic(nx=4, model="sph", precision="float32", settle=True, settle_seed=3)
    monkeypatch.setattr(packing, "_relax", _unsettled)  # a relaxation would raise
    read = hydrostatic(nx=4, model="sph", precision="float32", settle=True, settle_seed=3,
                       settle_relaxed=path)  # fmt: skip
    got, dx = read.meta["settled"], read.config.dx
    assert got["iterations"] > row["settled"]["iterations"]  # the float32 polish ran
    assert got["residual"] < 2 * own.meta["settled"]["residual"] < 1e-3  # m/s^2
    moved = np.max(np.abs(np.asarray(read.state.position, float) - x64)) / dx
    assert 0 < moved < 0.01
    with pytest.raises(ValueError, match="records no settled start of this tank"):
        hydrostatic(nx=4, settle=True, settle_seed=4, settle_relaxed=path)
    base = ["--kinds", "still", "--no-3d", "--json", str(tmp_path / "s.json"), "--packing", path]
    for args, why in (
        (["--nx", "4", "--settle", "4"], "its tank is 2D nx = 4 settled with seed 3, the "
         "matrix's 2D nx = 4 with seed 4"),
        (["--nx", "4,6", "--settle", "3"], "the matrix's 2D nx = 4, 2D nx = 6"),
        (["--nx", "4", "--settle", "3,4"], "give one seed with --settle"),
    ):  # fmt: skip
        assert main(base + args) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and why in err[0], err
    assert main(base[:-1] + [str(tmp_path / "s.json"), "--nx", "4", "--settle", "3"]) == 2
    assert "not a run file" in capsys.readouterr().err
