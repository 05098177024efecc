"""The bad-input catalogue of both command lines.

Every case must be refused before anything is simulated or compiled: one line on
stderr that names the problem, exit code 2, nothing on stdout, no traceback and no
output file. No case may build a scene (whose neighbour capacities take seconds to
compile). ``{tmp}`` in an argument is the test's temporary folder; the data files
named there are written by ``_files``.
"""

import importlib
import json
import subprocess
import sys

import h5py
import pytest

from calibrate.cli import main as calibrate_main
from jaxsph.cli import main as jaxsph_main

# The module that builds every tank scene (the dam break, the still tank, case files).
tank_module = importlib.import_module("jaxsph.scenes.tank")

RUN = ["jaxsph", "run", "dam-break"]
STILL = ["jaxsph", "run", "hydrostatic"]
# --resume of a run file whose run_args predate --settle-densities (written by _files).
OLD = ["jaxsph", "run", "--resume", "{tmp}/old.h5", "--out", "{tmp}/old.h5"]
FIT = ["calibrate", "fit"]
MM_CASE = FIT + ["--case", "martin_moyce_n2_2d.toml", "--data", "martin-moyce-1952-n2"]
MM_COLUMN = "martin-moyce-1952-n2-column.csv"

CASES = [
    # Not numbers, NaN and inf.
    (RUN + ["--t-end", "nan"], "t-end must be a finite number, not nan"),
    (RUN + ["--dt", "inf"], "dt must be a finite number, not inf"),
    (RUN + ["--cs", "abc"], "cs must be a number, not 'abc'"),
    (RUN + ["--nx", "2.5"], "nx must be a whole number, not '2.5'"),
    (FIT + ["--learning-rate", "nan"], "learning-rate must be a finite number"),
    (FIT + ["--init-t0", "nan"], "init-t0 must be a finite number"),
    (["calibrate", "gradcheck", "--t-end", "inf"], "t-end must be a finite number"),
    (["calibrate", "profile", "--values", "0.1,nan"], "--values must be a finite number"),
    (["calibrate", "profile", "--values", "0.1,abc"], "--values must be a number, not 'abc'"),
    (["jaxsph", "bench", "--deadline", "nan"], "deadline must be a finite number"),
    # Out of range.
    (RUN + ["--nx", "1"], "nx must be at least 2, not 1"),
    (RUN + ["--nx", "0"], "nx must be at least 2, not 0"),
    (RUN + ["--dim", "4"], "--dim: invalid choice: 4"),
    (RUN + ["--column-width", "-1"], "column width must be positive"),
    (RUN + ["--dx", "0.05"], "must divide the column width"),
    (RUN + ["--t-end", "0.1", "--save-every", "0.5"], "--save-every 0.5 s must not exceed"),
    (FIT + ["--iterations", "-1"], "iterations must be at least 0, not -1"),
    (FIT + ["--members", "0"], "members must be at least 1, not 0"),
    (FIT + ["--resolution-error", "-0.1"], "resolution-error must be >= 0, not -0.1"),
    (FIT + ["--scan", "2"], "scan must be at least 3, not 2"),
    (FIT + ["--values", "0.1,1.5,0.2"], "each C_S must lie in [0.0, 1.0]"),
    (FIT + ["--values", "0.1,0.2,0.1"], "give at least three different C_S"),
    (FIT + ["--values", "0.1,inf"], "--values must be a finite number"),
    (FIT + ["--method", "gradient", "--values", "0,0.1,0.2"], "it needs --method scan"),
    (FIT + ["--method", "scan", "--members", "1"], "--method scan fits --params cs or cs,t0"),
    (FIT + ["--params", "cs,eps"], "use --method gradient for eps"),
    (FIT + ["--method", "newton"], "--method: invalid choice: 'newton'"),
    (FIT + ["--precision", "mixed"], "--precision: invalid choice: 'mixed'"),
    (RUN + ["--precision", "half"], "--precision: invalid choice: 'half'"),
    (RUN + ["--integrator", "euler"], "--integrator: invalid choice: 'euler'"),
    (FIT + ["--nodes", "0"], "nodes must be at least 1, not 0"),
    (FIT + ["--decay", "2"], "--decay must be at most 1"),
    (FIT + ["--iterations", "5"], "--iterations sets the gradient steps, and --method scan"),
    (FIT + ["--ad-mode", "forward"], "--ad-mode sets the gradient steps, and --method scan"),
    (FIT + ["--init-cs", "0.9"], "--init-cs 0.9 is outside [0.0, 0.4]"),
    (FIT + ["--tau", "0"], "tau must be positive, not 0"),
    (FIT + ["--t-min", "10"], "fewer than two data points"),
    (["calibrate", "--nx", "1"], "nx must be at least 2, not 1"),
    (["calibrate", "gradcheck", "--t-end", "0.01"], "leaves fewer than two data points"),
    (["calibrate", "gradcheck", "--cs", "-0.1"], "cs must be >= 0"),
    (["calibrate", "profile", "--param", "eps", "--values=-0.1,0.2"], "must be >= 0"),
    (
        ["calibrate", "profile", "--param", "eps", "--values", "-0.1,0.2"],
        "then write --values=VALUE",
    ),
    # Names that are not among the choices.
    (RUN[:2] + ["nope"], "SCENE: invalid choice: 'nope'"),
    (RUN + ["--model", "foo"], "--model: invalid choice: 'foo'"),
    (RUN + ["--precision", "float16"], "--precision: invalid choice: 'float16'"),
    (RUN + ["--walls", "glass"], "--walls: invalid choice: 'glass'"),
    (["jaxsph", "bench", "--models", "foo"], "--models takes a comma list from sph,xsph,les"),
    (["jaxsph", "bench", "--nx", "15"], "--nx takes a comma list from 10,20,40,80"),
    (["jaxsph", "bench", "--precisions", "float16"], "--precisions takes a comma list"),
    (["jaxsph", "bench", "--continuity", "xsph"], "--continuity xsph uses the XSPH velocity"),
    (["jaxsph", "bench", "--integrator", "pc", "--mixed"], "set the matrix's rows, not --mixed"),
    (FIT + ["--params", "cs,zeta"], "cannot fit 'zeta'"),
    (FIT + ["--params", "cs2"], "cannot fit 'cs2'; choose a comma list from cs, eps, t0"),
    (FIT + ["--estimator", "foo"], "--estimator: invalid choice: 'foo'"),
    (FIT + ["--ad-mode", "sideways"], "--ad-mode: invalid choice: 'sideways'"),
    (["calibrate", "profile", "--param", "zeta"], "--param: invalid choice: 'zeta'"),
    (["calibrate", "profile", "--param", "t0", "--best-t0"], "--best-t0 profiles t0 out"),
    (["calibrate", "eddy", "--nu", "1e-3,abc"], "each of --nu must be a number, not 'abc'"),
    (["calibrate", "eddy", "--cs", "1.5"], "--cs 1.5: C_S must lie in [0.0, 1.0]"),
    (["calibrate", "eddy", "--nu", "1e-3,-1"], "each viscosity must be positive"),
    (["calibrate", "eddy", "--save-every", "1"], "longer than the data window"),
    # Options that contradict the model.
    (FIT + ["--model", "xsph", "--params", "cs"], "no eddy viscosity"),
    (FIT + ["--model", "sph"], "gradient is exactly zero"),
    (FIT + ["--model", "sph", "--params", "eps"], "no XSPH term"),
    (["calibrate", "eddy", "--model", "xsph"], "--model xsph has none"),
    (RUN + ["--model", "sph", "--wall-shear"], "--wall-shear acts on the eddy viscosity"),
    (RUN + ["--model", "sph", "--continuity", "xsph"], "--continuity xsph uses the XSPH"),
    # Missing, unreadable and malformed data files.
    (FIT + ["--data", "{tmp}/missing.csv"], "not a file"),
    (FIT + ["--data", "{tmp}"], "is a folder, not a CSV file"),
    (FIT + ["--data", "{tmp}/binary.csv"], "is not a text CSV file"),
    (FIT + ["--data", "{tmp}/text.csv"], "no data rows found"),
    (FIT + ["--data", "{tmp}/one.csv"], "fewer than two data points"),
    (FIT + ["--data", "{tmp}/backwards.csv"], "time must increase strictly"),
    (FIT + ["--data", "{tmp}/nolength.csv"], "no length scale; give --length"),
    (["calibrate", "profile", "--data", "{tmp}/binary.csv"], "is not a text CSV file"),
    # Output paths that cannot be written.
    (RUN + ["--out", "{tmp}"], "--out {tmp} is a folder"),
    (RUN + ["--out", "{tmp}/missing/x.h5"], "does not exist"),
    (RUN + ["--out", "{tmp}/x.txt"], "must end in .h5 or .hdf5"),
    (FIT + ["--json", "{tmp}/missing/fit.json"], "does not exist"),
    (FIT + ["--json", "{tmp}"], "--json {tmp} is a folder"),
    (FIT + ["--plot", "{tmp}/fit.xyz"], "--plot {tmp}/fit.xyz must end in"),
    (FIT + ["--cache", "{tmp}/text.csv"], "--cache {tmp}/text.csv is a file; give a folder"),
    (FIT + ["--cache", "{tmp}/missing/runs"], "does not exist"),
    (["calibrate", "gradcheck", "--json", "{tmp}/missing/g.json"], "does not exist"),
    (["calibrate", "profile", "--plot", "{tmp}/missing/p.png"], "does not exist"),
    (["calibrate", "eddy", "--json", "{tmp}"], "--json {tmp} is a folder"),
    (["jaxsph", "bench", "--json", "{tmp}/missing/b.json"], "does not exist"),
    (["jaxsph", "bench", "--plot", "{tmp}/b.txt"], "--plot {tmp}/b.txt must end in"),
    # Case files (_CASE is the valid one the others change).
    (RUN[:2] + ["{tmp}/nothere.toml"], "{tmp}/nothere.toml: no such case file"),
    (RUN[:2] + ["{tmp}/syntax.toml"], "{tmp}/syntax.toml: not valid TOML: "),
    (RUN[:2] + ["{tmp}/no_t_end.toml"], "{tmp}/no_t_end.toml: time.t_end: is missing"),
    (RUN[:2] + ["{tmp}/no_fluid.toml"], "fluid: is missing: give at least one [[fluid]]"),
    (RUN[:2] + ["{tmp}/unknown.toml"], "tank.colour: unknown key; expected dim, length"),
    (RUN[:2] + ["{tmp}/string.toml"], "tank.length: must be a number, not a string 'long'"),
    (RUN[:2] + ["{tmp}/nan.toml"], "model.cs: must be a finite number, not nan"),
    (RUN[:2] + ["{tmp}/dim4.toml"], "tank.dim: must be one of 2, 3, not 4"),
    (RUN[:2] + ["{tmp}/negative.toml"], "tank.height: must be > 0, not -0.5"),
    (RUN[:2] + ["{tmp}/particles1.toml"], "resolution.particles: must be at least 2, not 1"),
    (RUN[:2] + ["{tmp}/dx_and_n.toml"], "resolution: give either dx (m) or particles"),
    (RUN[:2] + ["{tmp}/model.toml"], "model.name: must be one of 'sph', 'xsph', 'les'"),
    (RUN[:2] + ["{tmp}/vector.toml"], "fluid[0].size: must have 2 numbers (x, y), not 3"),
    (RUN[:2] + ["{tmp}/outside.toml"], "fluid[0]: spans x from 0 to 0.7 m, outside the tank"),
    (RUN[:2] + ["{tmp}/overlap.toml"], "fluid[1]: overlaps fluid[0]"),
    (RUN[:2] + ["{tmp}/fraction.toml"], "fluid[0].size: 0.15 m along x is 20.55 dx, not a"),
    (RUN[:2] + ["{tmp}/open.toml"], "tank.faces.left: cannot be 'open' (an open side"),
    (RUN[:2] + ["{tmp}/width2d.toml"], "tank.width: only a 3D tank (dim = 3) has a width"),
    (RUN[:2] + ["{tmp}/save.toml"], "time.save_every: 2 s must not exceed time.t_end"),
    (RUN[:2] + ["{tmp}/shear.toml"], "model.physics.wall_shear: acts on the eddy viscosity"),
    (RUN[:2] + ["{tmp}/continuity.toml"], "model.physics.continuity: uses the XSPH velocity"),
    (RUN[:2] + ["{tmp}/obstacle_bc.toml"], "model.physics.obstacle: must be one of"),
    (RUN[:2] + ["{tmp}/integrator.toml"], "model.physics.integrator: must be one of 'pc', "),
    (RUN[:2] + ["{tmp}/obstacles.toml"], "obstacle[1]: overlaps obstacle[0]"),
    (RUN[:2] + ["{tmp}/obstacle_dx.toml"], "obstacle[0].size: 0.05 m along x is 6.849 dx"),
    (RUN[:2] + ["{tmp}/obstacle_out.toml"], "obstacle[0]: spans y from 0 to 0.7 m, outside"),
    (RUN[:2] + ["dam_break_2d.toml", "--model", "sph"], "--model: the case file dam_break_2d"),
    (RUN[:2] + ["{tmp}/gauge_kind.toml"], "gauges.p1.kind: must be one of 'pressure', 'height'"),
    (RUN[:2] + ["{tmp}/gauge_out.toml"], "gauges.p1.position: x = 0.9 m is outside the tank"),
    (RUN[:2] + ["{tmp}/gauge_count.toml"], "gauges.f.count: a quantile front needs 1 <= count"),
    (RUN[:2] + ["{tmp}/gauge_axis.toml"], "gauges.f.axis: must be one of 'x', 'y', not 'z'"),
    (RUN[:2] + ["{tmp}/settle_kind.toml"], "start.settle: must be true or false, not an integer 1"),
    (RUN[:2] + ["{tmp}/start_key.toml"], "start.jitter"),
    # Gauges as observables of a fit (MM_CASE: a shipped case with the gauge 'column').
    (FIT + ["--gauge-data", "column"], "--gauge-data 'column': give NAME=FILE.csv"),
    (FIT + ["--gauge-data", "p=x.csv"], "--gauge-data p: not a gauge of the scene"),
    (MM_CASE + ["--gauge-data", "column={tmp}/gone.csv"], "{tmp}/gone.csv: no such file"),
    (MM_CASE + ["--gauge-data", "column={tmp}/noerr.csv"], "states no measurement error"),
    (MM_CASE + ["--gauge-data", "column={tmp}/binary.csv"], "is not a text CSV file"),
    (MM_CASE + ["--gauge-data", "column={tmp}"], "is a folder, not a CSV file"),
    (MM_CASE + ["--observables", "front,p"], "--observables: unknown 'p'"),
    (MM_CASE + ["--gauge-data", "column=" + MM_COLUMN], "add it to --observables"),
    (MM_CASE + ["--nx", "20"], "--nx: the case file martin_moyce_n2_2d.toml sets the model"),
    (FIT + ["--case", "martin_moyce_n2_2d.toml"], "is not the column width L = 0.146 m"),
    (FIT + ["--case", "{tmp}/nothere.toml"], "{tmp}/nothere.toml: no such case file"),
    (MM_CASE + ["--data", "koshizuka-oka-1996,martin-moyce-1952-n2"], "give a single --data"),
    (FIT + ["--case", "{tmp}/fit_mixed.toml"], "calibrate runs float32 or float64"),
    # Settling needs water at rest.
    (RUN + ["--settle"], "--settle needs water at rest (hydrostatic), not dam-break"),
    (RUN[:2] + ["hydrostatic", "--settle-seed", "3"], "--settle-seed needs --settle"),
    (RUN[:2] + ["hydrostatic", "--settle", "--settle-seed", "-1"], "must be at least 0, not -1"),
    (STILL + ["--settle-densities", "hydrostatic"], "--settle-densities needs --settle"),
    (STILL + ["--settle", "--settle-densities", "x"], "--settle-densities: invalid choice: 'x'"),
    (RUN[:2] + ["{tmp}/start_densities.toml"], "start.densities: must be one of 'continuity'"),
    (RUN[:2] + ["{tmp}/densities_alone.toml"], "start.densities: needs settle = true"),
    (OLD + ["--settle", "--settle-densities", "hydrostatic"], "not --settle-densities hydrostatic"),
    # jaxsph gauges: the run file, and where its series go.
    (["jaxsph", "gauges", "{tmp}/none.h5"], "cannot read {tmp}/none.h5: no such file"),
    (["jaxsph", "gauges", "{tmp}"], "it is a folder, not a run file"),
    (["jaxsph", "gauges", "{tmp}/syntax.toml"], "file signature not found"),
    (["jaxsph", "gauges", "{tmp}/none.h5", "--csv", "{tmp}/g.txt"], "--csv {tmp}/g.txt must end"),
    (["jaxsph", "gauges", "{tmp}/none.h5", "--plot", "{tmp}"], "is a folder; give a file name"),
]

_CASE = """[tank]
dim = 2
length = 0.584
height = 0.584

[[fluid]]
size = [0.146, 0.292]

[model]
name = "les"

[resolution]
particles = 20

[time]
t_end = 1.0
"""


def _after(line: str, extra: str) -> tuple[str, str]:
    """The _BAD_CASES change that adds the lines ``extra`` after ``line`` of _CASE."""
    return line, f"{line}\n{extra}"


def _before(line: str, extra: str) -> tuple[str, str]:
    return line, f"{extra}\n{line}"


#: Bad case files: {name: (the lines of _CASE to change, what replaces them)}.
_BAD_CASES = {
    "fit_mixed": ('name = "les"', 'name = "les"\nprecision = "mixed"'),
    "syntax": ("[tank]", "[tank"),
    "no_t_end": ("t_end = 1.0", ""),
    "no_fluid": ("[[fluid]]\nsize = [0.146, 0.292]", ""),
    "unknown": _after("dim = 2", "colour = 'blue'"),
    "string": ("length = 0.584", "length = 'long'"),
    "nan": _after('name = "les"', "cs = nan"),
    "dim4": ("dim = 2", "dim = 4"),
    "negative": ("height = 0.584", "height = -0.5"),
    "particles1": ("particles = 20", "particles = 1"),
    "dx_and_n": _after("particles = 20", "dx = 0.01"),
    "model": ('name = "les"', 'name = "ke"'),
    "vector": ("size = [0.146, 0.292]", "size = [0.146, 0.292, 0.1]"),
    "outside": ("size = [0.146, 0.292]", "size = [0.7, 0.292]"),
    "overlap": _before("[model]", "[[fluid]]\nposition = [0.1, 0.0]\nsize = [0.146, 0.146]"),
    "fraction": (
        "[[fluid]]\nsize = [0.146, 0.292]",
        "[case]\nlength_scale = 0.146\n[[fluid]]\nsize = [0.15, 0.292]",
    ),  # fmt: skip
    "open": _after("height = 0.584", "faces = { left = 'open' }"),
    "width2d": _after("height = 0.584", "width = 0.1"),
    "save": _after("t_end = 1.0", "save_every = 2.0"),
    "shear": ('name = "les"', 'name = "sph"\nphysics = { wall_shear = true }'),
    "continuity": ('name = "les"', 'name = "sph"\nphysics = { continuity = "xsph" }'),
    "obstacle_bc": ('name = "les"', 'name = "les"\nphysics = { obstacle = "adami" }'),
    "integrator": ('name = "les"', 'name = "les"\nphysics = { integrator = "rk4" }'),
    "obstacles": _before(
        "[model]",
        "[[obstacle]]\nsize = [0.073, 0.073]\n[[obstacle]]\n"
        "position = [0.0365, 0.0]\nsize = [0.073, 0.073]",
    ),
    "obstacle_dx": _before("[model]", "[[obstacle]]\nposition = [0.3, 0.0]\nsize = [0.05, 0.0365]"),
    "gauge_kind": _after("t_end = 1.0", "[gauges.p1]\nkind = 'speed'"),
    "gauge_out": _after("t_end = 1.0", "[gauges.p1]\nkind = 'pressure'\nposition = [0.9, 0.1]"),
    "gauge_count": _after("t_end = 1.0", "[gauges.f]\nkind = 'front'\ndefinition = 'quantile'"),
    "gauge_axis": _after("t_end = 1.0", "[gauges.f]\nkind = 'front'\naxis = 'z'"),
    "settle_kind": _after("t_end = 1.0", "[start]\nsettle = 1"),
    "start_key": _after("t_end = 1.0", "[start]\njitter = 0.2"),
    "start_densities": _after("t_end = 1.0", "[start]\nsettle = true\ndensities = 'summation'"),
    "densities_alone": _after("t_end = 1.0", "[start]\ndensities = 'hydrostatic'"),
    "obstacle_out": _before("[model]", "[[obstacle]]\nposition = [0.3, 0.0]\nsize = [0.05, 0.7]"),
}


def _files(tmp):
    header = "# length_scale_m = 0.146\n"
    (tmp / "binary.csv").write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe\x00\x01")
    (tmp / "text.csv").write_text(header + "T,Z\nzero,one\ntwo,three\n")
    (tmp / "one.csv").write_text(header + "T,Z\n0.0,1.0\n")
    (tmp / "backwards.csv").write_text(header + "T,Z\n0.0,1.0\n0.5,1.2\n0.4,1.3\n")
    (tmp / "nolength.csv").write_text("T,Z\n0.0,1.0\n0.5,1.2\n1.0,1.5\n")
    (tmp / "noerr.csv").write_text("t_s,h_m\n0.05,0.1\n0.1,0.08\n")
    with h5py.File(tmp / "old.h5", "w") as f:  # a run file from before --settle-densities
        f.attrs["run_args"] = json.dumps({"scene": "hydrostatic", "settle": True})
    for name, (line, new) in _BAD_CASES.items():
        assert _CASE.count(line + "\n") == 1, line
        (tmp / f"{name}.toml").write_text(_CASE.replace(line + "\n", new + "\n"))


def _default_output(argv, tmp):
    """The output option each command is given where the case names none, so that a
    refused case can be checked to have written nothing."""
    if argv[0] == "jaxsph" and argv[1] == "run":
        return "--out", tmp / "out.h5"
    if argv[0] == "jaxsph" and argv[1] == "gauges":
        return "--csv", tmp / "out.csv"
    return "--json", tmp / "out.json"


def test_catalogue_is_large_and_distinct():
    assert len(CASES) >= 25
    assert len({tuple(a) for a, _ in CASES}) == len(CASES)


@pytest.mark.parametrize("argv,needle", CASES, ids=[" ".join(a[1:]) for a, _ in CASES])
def test_bad_input_is_one_line_exit_2_and_no_output(argv, needle, tmp_path, capsys, monkeypatch):
    def no_scene(**_):
        raise AssertionError("a scene was built: the input was not refused first")

    monkeypatch.setattr(tank_module, "assemble", no_scene)
    _files(tmp_path)
    before = set(tmp_path.rglob("*"))
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    option, default = _default_output(argv, tmp_path)
    if option not in argv:
        argv += [option, str(default)]
    main = jaxsph_main if argv[0] == "jaxsph" else calibrate_main
    assert main(argv[1:]) == 2
    out, err = capsys.readouterr()
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].strip(), err
    assert "Traceback" not in err
    assert needle.replace("{tmp}", str(tmp_path)) in lines[0], lines[0]
    assert out == ""
    assert set(tmp_path.rglob("*")) == before  # no output file, not even a partial one


def test_a_refused_command_prints_no_traceback_in_a_fresh_process(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "calibrate.cli", "--params", "cs2", "--json",
         str(tmp_path / "x.json")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "calibrate: error: argument --params: cannot fit 'cs2'; choose a comma list from "
        "cs, eps, t0"
    ]
    assert proc.stdout == "" and not (tmp_path / "x.json").exists()
