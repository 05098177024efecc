"""Command line: ``calibrate fit | gradcheck | profile | eddy``. Bad input: one line, exit 2.

With no subcommand, ``calibrate [fit options]`` runs ``fit``; bare ``calibrate`` is the
README's main job: a 2D fit of C_S (and the gate delay t0) to the Koshizuka & Oka front
at coarse resolution.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys

from calibrate.data import Z_WINDOW
from calibrate.loss import BOUNDS, FIT_NAMES, RESOLUTION_ERROR, SCAN_CS
from jaxsph.cli import (
    EXIT_BAD_INPUT,
    EXIT_FAILED,
    UsageError,
    _count,
    _finite,
    _nonneg,
    _Parser,
    _positive,
    add_model_args,
    add_version,
    check_dt,
    check_folder,
    check_output,
    check_plot,
    dt_help,
    model_args,
    use_every_core,
)
from jaxsph.driver import SimulationError
from jaxsph.scenes.base import enable_precision

#: The parameters a fit or a profile may vary from the command line.
FIT_PARAMS = FIT_NAMES


def _param_list(s: str) -> str:
    """argparse type for --params: a comma list from FIT_PARAMS (returned as given)."""
    names = [k.strip() for k in s.split(",") if k.strip()]
    bad = [k for k in names if k not in FIT_PARAMS]
    if bad or not names:
        raise argparse.ArgumentTypeError(
            f"cannot fit {','.join(bad) or 'nothing'!r}; choose a comma list from "
            f"{', '.join(FIT_PARAMS)}"
        )
    return s


def _number_list(option: str = "--values"):
    """argparse type for ``option``: comma-separated finite numbers (returned as given)."""

    def parse(s: str) -> str:
        for v in s.split(","):
            _finite(f"each of {option}")(v.strip())
        return s

    return parse


def _common(p, *, front_options: bool = True):
    """The options every subcommand shares; front_options: also --t-min and --tau, which
    choose how a fit compares the front."""
    p.add_argument(
        "--data",
        default="koshizuka-oka-1996",
        metavar="NAME_OR_CSV",
        help="dataset name (koshizuka-oka-1996, martin-moyce-1952-n2) or a CSV file of "
        "T,Z rows with a '# length_scale_m = L' header line or --length",
    )
    p.add_argument(
        "--length",
        type=_positive("length"),
        default=None,
        metavar="M",
        help="column width L (m) of a CSV dataset (default: the file's length_scale_m)",
    )
    add_model_args(p, precision="float64", precisions=("float32", "float64"))
    p.add_argument(
        "--nx",
        type=_count("nx", minimum=2),
        default=10,
        metavar="N",
        help="fluid particles across the column (jaxsph run uses 20)",
    )
    p.add_argument(
        "--dt",
        type=_positive("dt"),
        default=None,
        metavar="S",
        help=dt_help(),
    )
    if front_options:
        _front_options(p)
    p.add_argument("--json", default=None, metavar="FILE", help="write the result as JSON here")


def _front_options(p):
    p.add_argument(
        "--t-min",
        type=_nonneg("t-min"),
        default=0.0,
        metavar="S",
        help="leave out data points before this time (s)",
    )
    p.add_argument(
        "--tau",
        type=_positive("tau"),
        default=0.5,
        help="soft-front temperature in units of dx",
    )


# The options of --method gradient's descent, with their defaults; the scan takes no
# steps, so cmd_fit refuses any of them set to another value beside it.
GRADIENT_DEFAULTS = {
    "iterations": 15,
    "learning_rate": 0.3,
    "decay": 0.1,
    "joint_t0": False,
    "smooth": 0.0,
    "nodes": 3,
    "estimator": "ad",
    "ad_mode": "reverse",
}

_DEFAULTS_NOTE = (
    "Defaults suit a fit: float64 and nx 10 (jaxsph run defaults to float32 and nx 20)."
)


def build_parser():
    from calibrate.fit import SCALES

    p = _Parser(
        prog="calibrate",
        description="Fit C_S (and eps, t0) to surge-front data. With no subcommand the "
        "options are fit's: 'calibrate --nx 6' is 'calibrate fit --nx 6'. " + _DEFAULTS_NOTE,
    )
    add_version(p)
    sub = p.add_subparsers(dest="command", parser_class=_Parser)
    f = sub.add_parser(
        "fit",
        help="fit C_S +- sigma and t0 +- sigma to the data (the default subcommand)",
        description="Fit C_S and the gate delay t0 to surge-front (and height, gauge) "
        "data: by default an ensemble likelihood scanned over a C_S grid, which gives "
        "C_S +- sigma and t0 +- sigma; with --method gradient, gradient steps through "
        "the simulation (which can fit eps too). " + _DEFAULTS_NOTE,
    )
    _common(f)
    f.add_argument(
        "--params",
        type=_param_list,
        default="cs,t0",
        help="what to fit: a comma list from cs, eps, t0 (cs needs --model les, eps "
        "--model xsph or les)",
    )
    f.add_argument(
        "--init-cs",
        type=_nonneg("init-cs"),
        default=0.13,
        metavar="C_S",
        help="starting C_S, in [{:g}, {:g}]".format(*BOUNDS["cs"]),
    )
    f.add_argument(
        "--init-eps",
        type=_nonneg("init-eps"),
        default=0.5,
        metavar="EPS",
        help="starting XSPH eps, in [{:g}, {:g}]".format(*BOUNDS["eps"]),
    )
    f.add_argument(
        "--init-t0",
        type=_finite("init-t0"),
        default=0.0,
        metavar="S",
        help="starting gate delay t0 (s), in [{:g}, {:g}]".format(*BOUNDS["t0"]),
    )
    f.add_argument(
        "--iterations",
        type=_count("iterations", minimum=0),
        default=GRADIENT_DEFAULTS["iterations"],
        metavar="N",
        help="--method gradient: gradient steps (0: evaluate the starting point only)",
    )
    f.add_argument(
        "--learning-rate",
        type=_positive("learning-rate"),
        default=GRADIENT_DEFAULTS["learning_rate"],
        metavar="LR",
        help="--method gradient: first step size (Adam, cosine decay), in units of each "
        "parameter's scale: " + ", ".join(f"{v:g} for {k}" for k, v in SCALES.items()),
    )
    f.add_argument(
        "--decay",
        type=_positive("decay"),
        default=GRADIENT_DEFAULTS["decay"],
        metavar="F",
        help="--method gradient: final step size as a fraction of --learning-rate (cosine "
        "decay; 1 = fixed)",
    )
    f.add_argument(
        "--joint-t0",
        action="store_true",
        help="--method gradient: take gradient steps in t0 too, instead of using the best "
        "t0 for each C_S",
    )
    f.add_argument(
        "--smooth",
        type=_nonneg("smooth"),
        default=GRADIENT_DEFAULTS["smooth"],
        metavar="DC_S",
        help="--method gradient: follow the loss smoothed over C_S +- this (Gaussian), from "
        "an ensemble",
    )
    f.add_argument(
        "--nodes",
        type=_count("nodes", minimum=1),
        default=GRADIENT_DEFAULTS["nodes"],
        metavar="K",
        help="--method gradient: Gauss-Hermite nodes, runs per iteration that estimate the "
        "smoothed gradient (with --smooth; 3 nodes make it a central difference over "
        "+-sqrt(3) DC_S)",
    )
    f.add_argument(
        "--estimator",
        default=GRADIENT_DEFAULTS["estimator"],
        choices=("ad", "values"),
        help="--method gradient: smoothed gradient from the members' reverse-mode gradients "
        "(ad) or from their losses alone (values: forward runs, C_S only, robust to fine "
        "roughness)",
    )
    f.add_argument(
        "--ad-mode",
        default=GRADIENT_DEFAULTS["ad_mode"],
        choices=("reverse", "forward"),
        help="--method gradient: derivatives by reverse mode (jax.grad, default) or forward "
        "mode (one JVP per gradient variable: the same numbers, about half the time for C_S alone)",
    )
    f.add_argument(
        "--synthetic",
        type=_nonneg("synthetic"),
        default=None,
        metavar="C_S",
        help="twin experiment: the target is a run with this C_S",
    )
    f.add_argument(
        "--synthetic-t0",
        type=_nonneg("synthetic-t0"),
        default=None,
        help="gate delay t0 (s) of the --synthetic twin's data (default 0)",
    )
    f.add_argument(
        "--jitter",
        type=_nonneg("jitter"),
        default=0.05,
        help="largest initial displacement of the members, in units of dx",
    )
    f.add_argument(
        "--resolution-error",
        type=_nonneg("resolution-error"),
        default=RESOLUTION_ERROR,
        metavar="DX",
        help="the model's error (sd, in dx) of its front and height against the experiment, "
        "beside the data's own: a particle front is quantised to the spacing (default "
        "1/sqrt(12), uniform over one dx; 0 for none; a --synthetic twin takes 0)",
    )
    f.add_argument(
        "--seed", type=_count("seed", minimum=0), default=0, help="seed of the members' jitter"
    )
    f.add_argument(
        "--observables",
        default="front",
        help="comma list from front, height and the names of --gauge-data: the series the "
        "likelihood compares",
    )
    f.add_argument(
        "--case",
        default=None,
        metavar="FILE.toml",
        help="the scene from this case file (docs/scenes.md), with its gauges, instead of "
        "the dam break of --dim, --nx and the model options",
    )
    f.add_argument(
        "--gauge-data",
        action="append",
        default=None,
        metavar="NAME=FILE.csv",
        help="measured t (s), value rows for the case's gauge NAME, with their errors in the "
        "header (docs/calibration.md); repeat for more gauges",
    )
    f.add_argument(
        "--method",
        default="scan",
        choices=("scan", "gradient"),
        help="scan: the ensemble likelihood on a C_S grid (t0 profiled), smoothed, with "
        "C_S +- sigma from it; gradient: gradient steps from --init-cs",
    )
    for name, minimum, metavar, default, text in (
        ("members", 1, "M", 8, "ensemble members (jittered realisations) of the likelihood "
         "fit (1 with --method gradient and the front alone: the mean-square fit of one run)"),
        ("scan", 3, "N", 9, "--method scan: C_S values evenly over its bounds"),
        ("refine", 0, "K", 11, "--method scan: then this many more across the bottom of that "
         "scan"),
    ):  # fmt: skip
        f.add_argument(f"--{name}", type=_count(name, minimum=minimum), metavar=metavar,
                       default=default, help=text)  # fmt: skip
    f.add_argument(
        "--values",
        type=_number_list(),
        default=None,
        metavar="LIST",
        help="--method scan: comma-separated C_S values in [{:g}, {:g}] to scan instead of "
        "--scan's even grid over [{:g}, {:g}] (then --refine more across their "
        "bottom)".format(*SCAN_CS, *BOUNDS["cs"]),
    )
    f.add_argument(
        "--cache",
        default=None,
        metavar="DIR",
        help="write each ensemble run's histories into this folder as it finishes, and "
        "read back the runs it holds instead of running them again (keyed on the problem "
        "and the jaxsph version): run the same command again to resume an interrupted fit",
    )
    f.add_argument(
        "--plot", default=None, metavar="FILE.png", help="write a figure of the fit here"
    )
    g = sub.add_parser(
        "gradcheck",
        help="reverse-mode gradient against forward mode and finite differences",
        description="The loss's gradient in C_S and eps by reverse-mode AD, forward-mode "
        "AD and central finite differences at five step sizes. " + _DEFAULTS_NOTE,
    )
    _common(g)
    g.add_argument(
        "--t-end",
        type=_positive("t-end"),
        default=None,
        metavar="S",
        help="compare only data up to this time (s) (default: the whole window)",
    )
    g.add_argument(
        "--cs", type=_nonneg("cs"), default=0.13, metavar="C_S", help="C_S at which to check"
    )
    g.add_argument(
        "--eps", type=_nonneg("eps"), default=0.5, metavar="EPS", help="eps at which to check"
    )
    r = sub.add_parser(
        "profile",
        help="loss and gradient over a grid, in one vmapped call",
        description="The loss (and its derivative) at each of --values of one parameter, "
        "in one vmapped call. " + _DEFAULTS_NOTE,
    )
    _common(r)
    r.add_argument("--param", choices=FIT_PARAMS, default="cs", help="the parameter to vary")
    r.add_argument(
        "--values",
        type=_number_list(),
        default="0,0.05,0.1,0.15,0.2,0.25,0.3",
        metavar="LIST",
        help="comma-separated values of --param",
    )
    r.add_argument(
        "--best-t0",
        action="store_true",
        help="use the best t0 at each value (the loss with t0 profiled out), not t0 = 0",
    )
    r.add_argument(
        "--no-grad",
        action="store_true",
        help="forward runs only (the loss and t0, no derivative)",
    )
    r.add_argument(
        "--plot", default=None, metavar="FILE.png", help="write a figure of the profile here"
    )
    e = sub.add_parser(
        "eddy",
        help="the eddy viscosity of a C_S over a run, against constant viscosities",
        description="Run the dam break of a fit (the les model at --cs, to the end of the "
        "data window) and report the fluid's eddy viscosity nu_t at each frame, its time "
        "means and the Smagorinsky length C_S Delta; then run the xsph model with each "
        "constant viscosity of --nu and compare its front with the data and with the les "
        "front. " + _DEFAULTS_NOTE,
    )
    _common(e, front_options=False)
    e.add_argument("--cs", type=_nonneg("cs"), default=0.13, metavar="C_S",
                   help="C_S of the les run")  # fmt: skip
    e.add_argument("--nu", type=_number_list("--nu"), metavar="LIST",
                   help="comma list of constant viscosities (m^2/s) for xsph runs")  # fmt: skip
    e.add_argument("--save-every", type=_positive("save-every"), default=0.01, metavar="S",
                   help="frame interval (s) at which nu_t is evaluated")  # fmt: skip
    e.add_argument("--members", type=_count("members", minimum=1), default=4, metavar="M",
                   help="runs whose initial lattices differ by a seeded jitter")  # fmt: skip
    e.add_argument("--jitter", type=_nonneg("jitter"), default=0.05,
                   help="largest initial displacement of the members, in units of dx")  # fmt: skip
    e.add_argument("--seed", type=_count("seed", minimum=0), default=0,
                   help="seed of the members' jitter")  # fmt: skip
    return p


#: The options that a case file (--case) sets instead.
CASE_SETS = (
    "dim",
    "model",
    "stabilise",
    "wall_shear",
    "continuity",
    "integrator",
    "precision",
    "nx",
    "dt",
)


def read_case(a):
    """The Case of ``--case`` (None without one), read and checked; its model,
    dimension, resolution and precision then fill ``a``. UsageError names an option of
    the command line that the file sets, or the file's problem."""
    if getattr(a, "case", None) is None:
        return None
    if getattr(a, "case_read", None) is not None:
        return a.case_read
    from jaxsph import casefile

    defaults = vars(build_parser().parse_args([a.command or "fit"]))
    for k in CASE_SETS:
        if getattr(a, k) != defaults[k]:
            raise UsageError(f"--{k.replace('_', '-')}: the case file {a.case} sets the model, "
                             "resolution and time step; change them in the file")  # fmt: skip
    try:
        case = casefile.load(a.case)
    except casefile.CaseError as e:
        raise UsageError(str(e)) from None
    if case.precision not in ("float32", "float64"):
        raise UsageError(f"--case {a.case}: model.precision {case.precision!r}: calibrate "
                         "runs float32 or float64")  # fmt: skip
    a.model, a.dim, a.precision = case.model, case.dim, case.precision
    nx = case.length_scale / case.dx
    a.nx = round(nx) if math.isclose(nx, round(nx), rel_tol=1e-9) else nx
    a.case_read = case
    return case


def _case_scene(a, case, d, observables):
    """The scene of the case file ``a.case`` (its Case ``case``) for the dataset ``d``:
    UsageError where its length scale is not the dataset's column width and the front
    or height is among ``observables``."""
    from jaxsph import casefile

    in_units_of_l = {"front", "height"} & set(observables)
    if in_units_of_l and not math.isclose(case.length_scale, d.L, rel_tol=1e-9):
        raise UsageError(f"--case {a.case}: its length_scale {case.length_scale:g} m is not the "
                         f"column width L = {d.L:g} m of --data {d.name}, whose front and "
                         "height are in units of L")  # fmt: skip
    enable_precision(case.precision)
    try:
        return case.scene()
    except casefile.CaseError as e:
        raise UsageError(str(e)) from None


def _gauge_data(a, d, gauges):
    """The dataset ``d`` with the --gauge-data NAME=FILE.csv series added; UsageError
    for a malformed option, a name not among ``gauges`` (the case's) or a bad file."""
    from calibrate import data as expdata

    series = []
    for item in getattr(a, "gauge_data", None) or ():
        name, eq, path = item.partition("=")
        name, path = name.strip(), path.strip()
        if not eq or not name or not path:
            raise UsageError(f"--gauge-data {item!r}: give NAME=FILE.csv")
        if name not in gauges:
            have = f"its gauges are {', '.join(gauges)}" if gauges else "it has no gauges"
            raise UsageError(f"--gauge-data {name}: not a gauge of the scene ({have}; "
                             "declare gauges in a case file given by --case)")  # fmt: skip
        series.append(_read_data(f"--gauge-data {name}", path, expdata.load_gauge, path, name))
    try:
        return d.with_gauges(*series)
    except ValueError as e:
        raise UsageError(f"--gauge-data: {e}") from None


def problem_from_args(a, t_end: float | None = None):
    from calibrate.loss import Problem
    from jaxsph.scenes import dam_break

    d = load_data(a, t_end=t_end)
    case = read_case(a)
    d = _gauge_data(a, d, [g.name for g in case.gauges] if case else [])
    observables = _observables(a, d) if hasattr(a, "observables") else ("front",)
    if case is not None:
        scene = _case_scene(a, case, d, observables)
    else:
        overrides = model_args(a)
        if a.nx < 2:
            raise UsageError(f"--nx must be at least 2, not {a.nx}")
        scene = dam_break(
            dim=a.dim, nx=a.nx, model=a.model, column_width=d.L, dt=a.dt,
            precision=a.precision, physics_overrides=overrides, stabilise=a.stabilise,
        )  # fmt: skip
        check_dt(scene, a.dt)
    if t_end is not None:
        d = d.window(t_max=t_end)
    pb = Problem(scene=scene, data=d, t_min=a.t_min, tau_dx=a.tau)
    if case is not None:  # the front is compared while it is 0.2 L clear of the far wall
        pb = dataclasses.replace(pb, z_max=case.tank[0] / d.L - (4.0 - Z_WINDOW))
    if len(pb.window.T) < 2:
        raise UsageError("fewer than two data points are left in the window")
    return pb


def _read_data(option: str, path: str, load, *args, shipped=()):
    """load(*args) of the data file ``path`` that ``option`` names (or of a shipped name);
    UsageError for a folder, a file that is not UTF-8 text or cannot be read, and the
    ValueError of a malformed one."""
    if path not in shipped and os.path.isdir(path):
        raise UsageError(f"{option} {path} is a folder, not a CSV file")
    try:
        return load(*args)
    except UnicodeDecodeError:
        raise UsageError(f"{option} {path} is not a text CSV file (it is not UTF-8)") from None
    except OSError as e:
        raise UsageError(f"{option} {path}: cannot read it ({e.strerror})") from None
    except ValueError as e:
        raise UsageError(f"{option}: {e}") from None


def load_data(a, *, t_end: float | None = None):
    """The dataset --data names, windowed to --t-end where given; UsageError names the
    problem: a file that is missing, a folder, not text, or not T,Z rows (with a length
    scale and T increasing), or a window that leaves fewer than two points."""
    from calibrate import data as expdata

    d = _read_data("--data", a.data, expdata.load, a.data, a.length, shipped=expdata.NAMES)
    if t_end is not None:
        d = d.window(t_max=t_end)
        if len(d.T) < 2:
            raise UsageError(f"--t-end {t_end} leaves fewer than two data points")
    t_min = getattr(a, "t_min", 0.0)  # eddy has no --t-min
    if len(d.window(t_min=t_min).T) < 2:
        raise UsageError(
            f"--data {a.data}: fewer than two data points in the window (Z <= "
            f"{expdata.Z_WINDOW}, t >= --t-min {t_min:g} s)"
        )
    return d


def _check_outputs(a) -> None:
    """UsageError before any work where --json (or --plot) cannot be written, or the
    --cache folder cannot be made or written."""
    check_output(a.json, option="--json")
    check_plot(getattr(a, "plot", None))
    check_folder(getattr(a, "cache", None), option="--cache")


def _scan_grid(a):
    """The scan's C_S values: --values, checked (within SCAN_CS, at least three
    distinct), or --scan evenly over the bounds of C_S."""
    import numpy as np

    from calibrate.uncertainty import distinct

    if a.values is None:
        return np.linspace(*BOUNDS["cs"], a.scan)
    lo, hi = SCAN_CS
    v = np.asarray([float(x) for x in a.values.split(",")])
    if v.min() < lo or v.max() > hi:
        raise UsageError(f"--values {a.values}: each C_S must lie in [{lo}, {hi}]")
    v = v[distinct(v)]
    if len(v) < 3:
        raise UsageError(f"--values {a.values}: give at least three different C_S")
    return np.sort(v)


def _write_json(path, obj):
    """obj as standard JSON: a figure that is not finite (a scan fit has no Hessian of
    the NLL, for one) is written as null."""
    if path:
        from jaxsph.io import write_json

        write_json(path, obj)


def cmd_gradcheck(a) -> int:
    from calibrate.gradcheck import gradcheck

    _check_outputs(a)
    res = gradcheck(problem_from_args(a, t_end=a.t_end), cs=a.cs, eps=a.eps)
    for k, r in res["params"].items():
        print(
            f"{k:4s} AD {r['ad']:+.6e}   "
            + "  ".join(f"FD({h}) {v:+.6e}" for h, v in r["fd"].items())
        )
        print(f"     rel_err {r['rel_err']:.2e} at step {r['best_step']:g}; "
              f"forward-mode AD {r['ad_forward']:+.6e}")  # fmt: skip
    print(f"loss {res['loss']:.6e}")
    out = {k: v for k, v in res.items() if k != "problem"}
    _write_json(a.json, {**out, "nx": a.nx, "dim": a.dim, "precision": a.precision})
    return 0


def cmd_fit(a) -> int:

    from calibrate import data as expdata
    from calibrate.fit import at_bounds, fit
    from calibrate.loss import BOUNDS, checked_front_history

    names = [s.strip() for s in a.params.split(",") if s.strip()]
    for k in names:
        if k not in FIT_PARAMS:
            raise UsageError(f"cannot fit {k!r}; choose from {', '.join(FIT_PARAMS)}")
    if a.case is not None and "," in a.data:
        raise UsageError("--case models one experiment: give a single --data")
    read_case(a)  # its model decides what can be fitted
    # A parameter whose term the model leaves out has a gradient of exactly zero.
    if "cs" in names and a.model != "les":
        raise UsageError(
            f"--model {a.model} has no eddy viscosity, so the loss does not depend on C_S "
            "(its gradient is exactly zero): fit cs with --model les"
        )
    if "eps" in names and a.model == "sph":
        raise UsageError(
            "--model sph has no XSPH term, so the loss does not depend on eps (its gradient "
            "is exactly zero): fit eps with --model xsph or les"
        )
    if a.method == "scan" and (
        not set(names) <= {"cs", "t0"}
        or "cs" not in names
        or not (a.members > 1 or a.observables.strip() != "front" or a.synthetic_t0 is not None)
    ):
        raise UsageError(
            "--method scan fits --params cs or cs,t0 by the ensemble likelihood "
            "(--members > 1, --observables height or --synthetic-t0); use "
            "--method gradient for eps or for the mean-square fit of one run"
        )
    if a.iterations < 0:
        raise UsageError(f"--iterations must be >= 0, not {a.iterations}")
    if a.decay > 1:
        raise UsageError(f"--decay must be at most 1, not {a.decay}")
    if a.smooth > 0 and "cs" not in names:
        raise UsageError("--smooth smooths the loss in C_S: add cs to --params")
    init = {"cs": a.init_cs, "eps": a.init_eps, "t0": a.init_t0}
    for k in names:
        lo, hi = BOUNDS[k]
        if not lo <= init[k] <= hi:
            raise UsageError(f"--init-{k.replace('_', '-')} {init[k]} is outside [{lo}, {hi}]")
    if a.method == "gradient" and "cs" in names and init["cs"] == 0:
        raise UsageError(
            "--init-cs 0 is a stationary point (nu_t ~ C_S^2, and the smoothed loss is even "
            "in C_S): start above 0"
        )
    if a.method == "scan":
        for k, default in GRADIENT_DEFAULTS.items():
            if getattr(a, k) != default:
                raise UsageError(
                    f"--{k.replace('_', '-')} sets the gradient steps, and --method scan "
                    "takes none: drop it, or add --method gradient"
                )
    _check_outputs(a)
    if a.values is not None and a.method != "scan":
        raise UsageError("--values is the scan's grid of C_S: it needs --method scan")
    grid = _scan_grid(a)
    if "," in a.data:
        return _fit_joint(a, names)
    pb = likelihood_problem(problem_from_args(a), a)
    if a.synthetic is not None:
        pb = synthetic_problem(pb, a.synthetic, t0=a.synthetic_t0 or 0.0)
    sc = pb.scene
    theta0 = {k: init[k] for k in names}
    sc0 = sc.with_params(**{k: v for k, v in init.items() if k in ("cs", "eps")})
    what = "NLL" if pb.likelihood else "loss"

    def show(rec):
        if a.method == "scan":
            print(f"scan {rec['iteration']:3d}  C_S {rec['cs']:.4f}  NLL {rec['loss']:.4f}  "
                  f"best t0 {1e3 * rec['t0']:.2f} ms", flush=True)  # fmt: skip
            return
        parts = "  ".join(
            f"{k} {rec[k]:.5f}" + (f" (grad {rec['grad_' + k]:+.3e})" if "grad_" + k in rec else "")
            for k in names
        )
        print(
            f"iter {rec['iteration']:3d}  {what} {rec['loss']:.5e}  {parts}"
            f"  lr {rec['learning_rate']:.3g}",
            flush=True,
        )

    ens = (f"; {pb.members} members jittered by {pb.jitter:g} dx (seed {pb.seed}), "
           f"{'+'.join(pb.observables)}, resolution error {pb.resolution_error:.3g} dx"
           if pb.likelihood else "")  # fmt: skip
    print(
        f"fitting {', '.join(names)} to {pb.data.name} (L = {pb.data.L} m): "
        f"{sc.config.dim}D, nx {a.nx}, {sc.config.n_fluid} fluid particles, "
        f"{pb.n_blocks * sc.config.rebuild_every} steps of {sc.config.dt:g} s{ens}",
        flush=True,
    )
    scan = est = ev_scan = None
    limits = BOUNDS
    if a.method == "scan":
        from calibrate.fit import scan_fit
        from calibrate.uncertainty import history_evaluator

        pb_scan = dataclasses.replace(pb, scene=sc0)
        ev_scan = history_evaluator(pb_scan, cache=a.cache)
        res, scan, est = scan_fit(pb_scan, grid, refine=a.refine, callback=show,
                                  evaluate=ev_scan)  # fmt: skip
        # The scan's C_S lies within the values it ran, which may reach past BOUNDS.
        limits = dict(BOUNDS, cs=(float(min(scan.cs)), float(max(scan.cs))))
    else:
        res = fit(
            dataclasses.replace(pb, scene=sc0),
            theta0,
            iterations=a.iterations,
            learning_rate=a.learning_rate,
            decay=a.decay,
            profile_t0=not a.joint_t0,
            smooth=a.smooth,
            nodes=a.nodes if a.smooth > 0 else 1,
            estimator=a.estimator,
            ad_mode=a.ad_mode,
            callback=show,
        )
    theta = {**{k: float(sc0.params._asdict()[k]) for k in ("cs", "eps")}, "t0": 0.0}
    theta_fit = {**theta, **res.theta}

    def rms(th):
        p = sc0.params.replace(cs=th["cs"], eps=th["eps"])
        t, x, _ = checked_front_history(pb, p)
        return expdata.front_rms(t, x, pb.window, shift=th["t0"]), (t, x)

    rms0, h0 = rms(theta)
    rms1, h1 = rms(theta_fit)
    print("fitted: " + "  ".join(f"{k} {theta_fit[k]:.5f}" for k in ("cs", "eps", "t0")))
    print(f"front RMS dZ: before {rms0:.4f}  after {rms1:.4f}   ({res.seconds:.1f} s)")
    unc = band = None
    horizon_s = spread = None
    if pb.likelihood and "cs" in names:
        # A scan fits cs (and t0) only, so its runs share the report's eps and its
        # evaluator (compiled, and holding every C_S it ran) answers the report too.
        unc, band, scan, horizon_s, spread = _uncertainty_report(
            dataclasses.replace(pb, scene=sc0.with_params(eps=theta_fit["eps"])),
            theta_fit, fit_t0="t0" in names, plot=bool(a.plot), scan=scan, estimate=est,
            cache=a.cache, evaluate=ev_scan,
        )  # fmt: skip
    ratios = step_limit_check(pb, sc0.params.replace(cs=theta_fit["cs"], eps=theta_fit["eps"]))
    pinned = at_bounds({k: theta_fit[k] for k in names}, bounds=limits)
    for k, side in pinned.items():
        print(
            f"note: {k} ended on its {side} bound {limits[k][side == 'upper']:g}: the loss is "
            f"lowest at or past the edge of [{limits[k][0]:g}, {limits[k][1]:g}], so this is "
            "the bound, not an interior fit"
        )

    def num(x):
        return None if x is None or not math.isfinite(x) else float(x)

    _write_json(
        a.json,
        {
            "cs": theta_fit["cs"],
            "eps": theta_fit["eps"],
            "t0": theta_fit["t0"],
            "cs_std": num(unc.cs_std) if unc else None,
            "cs_laplace": num(est.cs_laplace) if est else None,
            "cs_mc": num(est.cs_mc) if est else None,
            "t0_mc": num(est.t0_mc) if est else None,
            "birge": num(est.birge) if est else None,
            "method": a.method,
            "t0_std": num(unc.t0_std) if unc else None,
            "corr_cs_t0": num(unc.corr) if unc else None,
            "cs_widening": num(spread.cs_widening) if spread else None,
            "t0_widening": num(spread.t0_widening) if spread else None,
            "members": pb.members,
            "horizon_s": horizon_s,
            "likelihood": pb.likelihood,
            "observables": list(pb.observables),
            "jitter": pb.jitter,
            "seed": pb.seed,
            "nll_hessian": unc.hessian.tolist() if unc else None,
            "profile": None
            if scan is None
            else {
                "cs": scan.cs.tolist(),
                "nll": scan.nll.tolist(),
                "t0": scan.t0.tolist(),
                "used": None if est is None else est.used.tolist(),
            },  # fmt: skip
            "loss_initial": res.loss_initial,
            "loss_final": res.loss_final,
            "rms_initial": rms0,
            "rms_final": rms1,
            "fitted": names,
            "at_bounds": pinned,
            "t0_profiled": "t0" in names and not a.joint_t0,
            "learning_rate": a.learning_rate,
            "decay": a.decay,
            "smooth": a.smooth,
            "nodes": a.nodes if a.smooth > 0 else 1,
            "estimator": a.estimator,
            "ad_mode": a.ad_mode,
            "seconds": res.seconds,
            "dt_over_step_limits": ratios,
            "data": pb.data.name,
            "nx": a.nx,
            "dim": a.dim,
            "history": res.history,
        },
    )
    if a.plot:
        plot_fit(a.plot, pb, h0, h1, theta, theta_fit, res.history, band=band, scan=scan,
                 estimate=est)  # fmt: skip
    return 0


def _fit_joint(a, names) -> int:
    """calibrate fit --data A,B,...: one C_S, a t0 per experiment (fit.joint_scan_fit);
    each dataset compared through the requested observables it has."""
    import time

    import numpy as np

    from calibrate.fit import joint_scan_fit
    from calibrate.uncertainty import (
        history_evaluator,
        joint_spread,
        realisation_parts,
        widening_factors,
    )

    datasets = [s.strip() for s in a.data.split(",") if s.strip()]
    if len(datasets) < 2 or len(set(datasets)) != len(datasets):
        raise UsageError(f"--data {a.data!r}: a joint fit names two or more different datasets")
    if a.method != "scan":
        raise UsageError("a joint fit of several datasets is a profile scan: --method scan")
    if a.synthetic is not None:
        raise UsageError("--synthetic replaces one dataset's points: give a single --data")
    want = [s.strip() for s in a.observables.split(",") if s.strip()]
    problems = []
    for name in datasets:
        b = argparse.Namespace(**{**vars(a), "data": name})
        d = load_data(b)
        have = [k for k in want if k == "front" or getattr(d, k, None) is not None]
        b.observables = ",".join(have or ["front"])
        problems.append(likelihood_problem(problem_from_args(b), b))
    for pb in problems:
        c = pb.scene.config
        print(f"{pb.data.name} (L = {pb.data.L} m): {c.dim}D, nx {a.nx}, {c.n_fluid} fluid "
              f"particles, {pb.n_blocks * c.rebuild_every} steps of {c.dt:g} s; "
              f"{pb.members} members jittered by {pb.jitter:g} dx (seed {pb.seed}), "
              f"{'+'.join(pb.observables)}, resolution error {pb.resolution_error:.3g} dx",
              flush=True)  # fmt: skip

    def show(k, c, f, s):
        print(f"scan {problems[k].data.name:>22s}  C_S {c:.4f}  NLL {f:.4f}  best t0 "
              f"{1e3 * s:.2f} ms", flush=True)  # fmt: skip

    grid = _scan_grid(a)
    start = time.perf_counter()
    evs = [history_evaluator(pb, cache=a.cache) for pb in problems]
    scans, joint, est = joint_scan_fit(problems, grid, refine=a.refine, evaluate=evs,
                                       callback=show)  # fmt: skip
    seconds = time.perf_counter() - start
    widening = None
    if a.members > 1 and math.isfinite(est[0].cs_std):
        # How far one more realisation of each experiment moves the joint fit (its
        # members' correlation in time and its misfit, uncertainty.joint_spread): three
        # ensemble runs per experiment; the sigmas widened by it, never narrowed.
        parts = [realisation_parts(pb, est[0].cs, ek.t0, evaluate=ev)
                 for pb, ek, ev in zip(problems, est, evs, strict=True)]  # fmt: skip
        try:
            widening = widening_factors(*joint_spread(parts, [ek.birge for ek in est]))
        except np.linalg.LinAlgError:  # a derivative column of zeros: no curvature
            widening = np.full(len(est) + 1, np.nan)
        if np.all(np.isfinite(widening)):
            est = [ek._replace(cs_std=ek.cs_std * widening[0],
                               t0_std=ek.t0_std * widening[k + 1])
                   for k, ek in enumerate(est)]  # fmt: skip
        else:
            print("note: the linearised spread of the realisations is singular at the fit; "
                  "the sigmas are not widened for points correlated in time")  # fmt: skip
            widening = None
    e = est[0]
    print(f"C_S = {e.cs:.4f} +- {e.cs_std:.4f} (profile likelihood) +- {e.cs_mc:.4f} (Monte "
          f"Carlo)   from {int(e.used.sum())} of {len(e.used)} points of the summed "
          f"profile; Laplace sigma {e.cs_laplace:.4f}   ({seconds:.1f} s)")  # fmt: skip
    for pb, ek in zip(problems, est, strict=True):
        print(f"  t0 {pb.data.name}: {1e3 * ek.t0:.2f} +- {1e3 * ek.t0_std:.2f} +- "
              f"{1e3 * ek.t0_mc:.2f} (Monte Carlo) ms   corr "
              f"with C_S {ek.corr:+.2f}   chi^2 / dof {ek.birge:.1f}"
              + (" (its NLL divided by it)" if ek.birge > 1 else ""))  # fmt: skip
    if widening is not None:
        moves = ", ".join(f"t0 {pb.data.name} {f:.2f}x"
                          for pb, f in zip(problems, widening[1:], strict=True))  # fmt: skip
        print(f"correlation in time: one more realisation of each experiment moves C_S "
              f"{widening[0]:.2f}x, {moves} as far as the NLLs' independent points and "
              f"misfits say (linearised over {a.members} members each); the sigmas above "
              f"are widened by that, never narrowed")  # fmt: skip
    if a.plot:
        plot_joint(a.plot, problems, scans, joint, e)
    _write_json(
        a.json,
        {"cs": e.cs, "cs_std": e.cs_std, "cs_laplace": e.cs_laplace, "cs_mc": e.cs_mc,
         "t0": {pb.data.name: ek.t0 for pb, ek in zip(problems, est, strict=True)},
         "t0_std": {pb.data.name: ek.t0_std for pb, ek in zip(problems, est, strict=True)},
         "t0_mc": {pb.data.name: ek.t0_mc for pb, ek in zip(problems, est, strict=True)},
         "corr_cs_t0": {pb.data.name: ek.corr for pb, ek in zip(problems, est, strict=True)},
         "birge": {pb.data.name: ek.birge for pb, ek in zip(problems, est, strict=True)},
         "cs_widening": None if widening is None else float(widening[0]),
         "t0_widening": None if widening is None else
         {pb.data.name: float(f) for pb, f in zip(problems, widening[1:], strict=True)},
         "members": a.members, "jitter": a.jitter, "seed": a.seed, "method": "scan",
         "data": datasets, "observables": [list(pb.observables) for pb in problems],
         "profile": {"cs": joint.cs.tolist(), "nll": joint.nll.tolist(),
                     "used": e.used.tolist(),
                     "each": {pb.data.name: s.nll.tolist()
                              for pb, s in zip(problems, scans, strict=True)}},
         "seconds": seconds, "nx": a.nx, "dim": a.dim, "fitted": names},
    )  # fmt: skip
    return 0


def plot_joint(path, problems, scans, joint, estimate) -> None:
    """The joint fit's profiles: each experiment's NLL (t0 profiled, divided by its
    Birge ratio) and their sum, each less its minimum, with C_S +- sigma."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from calibrate.uncertainty import birge_ratio

    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    for pb, sc in zip(problems, scans, strict=True):
        order, b = np.argsort(sc.cs), birge_ratio(sc)
        f = np.asarray(sc.nll) / b
        ax.plot(sc.cs[order], (f - f.min())[order], "o-", ms=3,
                label=f"{pb.data.name} ({'+'.join(pb.observables)}), NLL / {b:.1f}")  # fmt: skip
    order = np.argsort(joint.cs)
    f = np.asarray(joint.nll)
    ax.plot(joint.cs[order], (f - f.min())[order], "k-", lw=2, label="sum")
    ax.axvspan(estimate.cs - estimate.cs_std, estimate.cs + estimate.cs_std, color="C3",
               alpha=0.15, label=f"C_S = {estimate.cs:.3f} +- {estimate.cs_std:.3f}")  # fmt: skip
    ax.axhline(0.5, color="k", lw=0.8, ls="--")
    ax.set_ylim(-1, max(5.0, min(3 * SMOOTH_PLOT, 1.1 * float(np.max(f - f.min())))))
    ax.set_xlabel("C_S")
    ax.set_ylabel("profile NLL - min (t0 profiled per experiment)")
    ax.set_title("joint fit: one C_S, a t0 per experiment (dashed: 1 sigma)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def _observables(a, d) -> tuple[str, ...]:
    """--observables as a tuple, checked against the dataset ``d``: each name once,
    among front, height (where ``d`` has one) and the names of --gauge-data, every one
    of which must be compared."""
    from jaxsph.experiments import SERIES

    obs = tuple(s.strip() for s in a.observables.split(",") if s.strip())
    gauges = tuple(g.name for g in d.gauges)
    for k in obs:
        if k not in SERIES + gauges:
            raise UsageError(f"--observables: unknown {k!r}; choose from "
                             f"{', '.join(SERIES + gauges)} (gauges: --gauge-data)")  # fmt: skip
    if not obs or len(set(obs)) != len(obs):
        raise UsageError(f"--observables must name each series once: {a.observables!r}")
    unused = [g for g in gauges if g not in obs]
    if unused:
        raise UsageError(f"--gauge-data {unused[0]}: add it to --observables to compare it")
    if "height" in obs and d.height is None:
        raise UsageError(f"--observables height: dataset {d.name} has no height series")
    return obs


def likelihood_problem(pb, a):
    """The problem with the ensemble likelihood switched on where the options ask for it
    (more than one member, the height, or a twin with a gate delay); otherwise as is
    (the mean-square fit of the front)."""
    obs = _observables(a, pb.data)
    if a.seed < 0:
        raise UsageError(f"--seed must be >= 0, not {a.seed}")
    if a.synthetic_t0 is not None and a.synthetic is None:
        raise UsageError("--synthetic-t0 is the gate delay of a twin: give --synthetic CS too")
    if not (a.members > 1 or obs != ("front",) or a.synthetic_t0 is not None):
        return pb
    pb = dataclasses.replace(pb, likelihood=True, observables=obs, members=a.members,
                             jitter=a.jitter, seed=a.seed,
                             resolution_error=a.resolution_error)  # fmt: skip
    from calibrate.likelihood import series

    series(pb)  # a series without a stated error: one line, exit 2
    return pb


def _uncertainty_report(
    pb, theta, *, fit_t0: bool, plot: bool, scan=None, estimate=None, cache=None, evaluate=None
):
    """C_S +- sigma and t0 +- sigma at the fit, printed: from the scan fit's estimate
    (uncertainty.scan_estimate) where there is one, else the Laplace approximation at
    the gradient fit's end (uncertainty.uncertainty, three ensemble runs). Then the
    horizon of the members' derivatives; with ``plot`` the ensemble band at the fit and
    a profile-likelihood scan over C_S (``scan`` where one was made: its interval is
    printed). With an ensemble the sigmas are then widened by how far one more
    realisation moves the fit (uncertainty.realisation_spread, three ensemble runs).
    evaluate: pb's ensemble evaluator (uncertainty.history_evaluator) to reuse, with
    the runs it holds; else one is built, writing to ``cache``.
    Returns (Uncertainty, band, scan, horizon, Spread or None)."""
    import numpy as np

    from calibrate.uncertainty import (
        CS_STEP,
        HORIZON_WINDOW,
        Uncertainty,
        distinct,
        history_evaluator,
        horizon,
        member_derivatives,
        profile_interval,
        profile_scan,
        realisation_spread,
        uncertainty,
    )

    ev = history_evaluator(pb, cache=cache) if evaluate is None else evaluate
    cs, t0 = theta["cs"], theta["t0"]
    if estimate is not None:
        e = estimate
        u = Uncertainty(e.cs, e.t0, e.cs_std, e.t0_std, e.corr, np.full((2, 2), np.nan),
                        float("nan"))  # fmt: skip
        print(f"C_S = {e.cs:.4f} +- {e.cs_std:.4f} (profile likelihood) +- {e.cs_mc:.4f} "
              f"(Monte Carlo, {pb.members} members)   t0 = {1e3 * e.t0:.2f} +- "
              f"{1e3 * e.t0_std:.2f} (profile likelihood) +- {1e3 * e.t0_mc:.2f} (Monte "
              f"Carlo) ms   corr {e.corr:+.2f}")  # fmt: skip
        print(f"  from {int(e.used.sum())} of {len(e.used)} scan points (NLL scatter "
              f"{e.residual_sd:.2f} about a degree-{e.degree} fit); Laplace sigma at its "
              f"minimum {e.cs_laplace:.4f}")  # fmt: skip
        if e.birge > 1:
            print(f"note: the model misses the data by more than its errors allow (chi^2 / "
                  f"dof = {e.birge:.3g} at the minimum): every sigma is widened by "
                  f"sqrt({e.birge:.3g}) = {math.sqrt(e.birge):.3g}")  # fmt: skip
        if math.isfinite(e.cs_laplace) and not 0.67 < e.cs_laplace / e.cs_std < 1.5:
            print("note: the profile is not quadratic near its minimum, so the Laplace "
                  "sigma differs from the profile's spread; the spread is the one to "
                  "use")  # fmt: skip
        if e.at_edge:
            print("note: the smoothed profile is lowest at the edge of the scanned points: "
                  "the minimum may lie beyond them")  # fmt: skip
    else:
        u = uncertainty(pb, cs, t0=t0, fit_t0=fit_t0, evaluate=ev)
        print(f"C_S = {u.cs:.4f} +- {u.cs_std:.4f}   t0 = {1e3 * u.t0:.2f} +- "
              f"{1e3 * u.t0_std:.2f} ms   corr {u.corr:+.2f}   (Laplace, central "
              f"difference {CS_STEP} in C_S)")  # fmt: skip
        if not math.isfinite(u.cs_std):
            print("note: the NLL's curvature at the fit is not positive definite: no "
                  "minimum there, so no sigma")  # fmt: skip
    spread = None
    if pb.members > 1 and math.isfinite(u.cs_std):
        # Above a Birge ratio B the sigmas already carry a misfit of (B - 1) v per point
        # beside the members' scatter: only the members' share is widened.
        b = estimate.birge if estimate is not None else 1.0
        spread = realisation_spread(pb, cs, u.t0, fit_t0=fit_t0, birge=b, evaluate=ev)
        f_cs, f_t0 = spread.cs_widening, spread.t0_widening if fit_t0 else 1.0
        if not (math.isfinite(f_cs) and math.isfinite(f_t0)):
            print("note: the linearised spread of the realisations is not finite at the "
                  "fit; the sigmas are not widened for points correlated in time")  # fmt: skip
            f_cs = f_t0 = 1.0
        spread = spread._replace(cs_widening=f_cs, t0_widening=f_t0 if fit_t0 else math.nan)
        u = u._replace(cs_std=u.cs_std * f_cs, t0_std=u.t0_std * f_t0)
        said = f"C_S +- {u.cs_std:.4f}" + (f", t0 +- {1e3 * u.t0_std:.2f} ms" if fit_t0 else "")
        print(f"correlation in time: one more realisation moves C_S {spread.cs_factor:.2f}x "
              + (f"and t0 {spread.t0_factor:.2f}x " if fit_t0 else "")
              + f"as far as the NLL's independent points say (linearised over {pb.members} "
              f"members); sigma widened by that, never narrowed"
              + (f" (with the misfit: {f_cs:.2f}x, {f_t0:.2f}x)" if b > 1 else "")
              + f": {said}")  # fmt: skip
    h = None
    if pb.members > 1:
        t, _, dx = member_derivatives(pb, cs)
        h = horizon(t, dx)
        said = (f"{h:.3f} s (after it the members' dZ/dC_S scatter more than their mean "
                f"at most times of every {1e3 * HORIZON_WINDOW:g} ms)"
                if h is not None else "none within the window")  # fmt: skip
        print(f"derivative horizon: {said}")
    band = None
    if plot and scan is None:
        width = 3 * u.cs_std if math.isfinite(u.cs_std) else 0.1
        grid = np.clip(cs + width * np.linspace(-1, 1, 9), *BOUNDS["cs"])
        scan = profile_scan(pb, grid[distinct(grid)], evaluate=ev)
    if plot:
        band = ev(cs)
    if scan is not None and estimate is None:
        lo, hi = profile_interval(scan)
        print(f"profile likelihood: 1-sigma interval [{lo:.4f}, {hi:.4f}]")
    return u, band, scan, h, spread


def step_limit_check(pb, params) -> dict[str, float]:
    """Run the problem's scene forward at ``params`` over the fitted window and print
    its largest dt / step limit (section 3), with a note where dt broke one: the
    gradient rollouts do not check the limits, the forward driver does."""
    from jaxsph.driver import simulate
    from jaxsph.integrate import LIMITS

    res = simulate(dataclasses.replace(pb.scene, params=params), t_end=pb.t_end,
                   save_every=pb.t_end)  # fmt: skip
    out = {k: float(r) for k, r in zip(LIMITS, res.dt_ratios, strict=True)}
    print("largest dt / step limit at the fit: "
          + ", ".join(f"{k} {r:.2f}" for k, r in out.items()))  # fmt: skip
    broken = [k for k, r in out.items() if r > 1.0]
    if broken:
        print(f"note: dt breaks the {' and '.join(broken)} step limit at the fit; pass a "
              "smaller --dt to trust it")  # fmt: skip
    return out


def synthetic_problem(pb, cs_true: float, *, t0: float = 0.0):
    """Replace the data by the model's own with C_S = cs_true, read at t - t0.

    Mean-square problems: the unjittered run's front, no noise. Likelihood problems:
    one realisation with another seed (pb.seed + 1, pb.jitter) for every observed
    series (gauges too), plus Gaussian noise of the series' stated measurement error (seeded too):
    the experiment is one realisation, measured with that error."""
    import numpy as np

    from calibrate.loss import checked_front_history

    d = pb.window
    tag = f"synthetic(cs={cs_true}, t0={t0:g})"
    if not pb.likelihood:
        p = pb.scene.params.replace(cs=cs_true)
        t, x, pb = checked_front_history(pb, p)
        z = np.interp(d.t - t0, np.asarray(t), np.asarray(x)) / d.L
        return dataclasses.replace(pb, data=dataclasses.replace(d, Z=z, name=tag), t_min=0.0)
    from calibrate.likelihood import series
    from calibrate.uncertainty import history_evaluator

    pb = dataclasses.replace(pb, resolution_error=0.0)  # the data share the model's lattice
    twin = dataclasses.replace(pb, members=1, seed=pb.seed + 1)
    t, hist = history_evaluator(twin)(cs_true)
    rng = np.random.default_rng(pb.seed + 1)
    new = {}
    for s, h in zip(series(pb), hist, strict=True):
        y = np.interp(s.t - t0, t, h[0]) / s.scale
        new[s.label] = y + s.sd * rng.standard_normal(len(y))
    out = dataclasses.replace(d, Z=new.get("front", d.Z), name=tag)
    if "height" in new:
        out = dataclasses.replace(out, height=dataclasses.replace(d.height, y=new["height"]))
    gauges = tuple(dataclasses.replace(g, y=new.get(g.name, g.y)) for g in d.gauges)
    return dataclasses.replace(pb, data=dataclasses.replace(out, gauges=gauges), t_min=0.0)


#: Height (NLL units) of the profile panel's view, in thirds.
SMOOTH_PLOT = 10.0


def plot_fit(path, pb, h0, h1, theta0, theta1, history, *, band=None, scan=None,
             estimate=None):  # fmt: skip
    """The front before and after the fit over the data, and the loss history; with
    ``band`` (t, histories of the ensemble at the fit) the members' mean +- sd of every
    observed series over the data and their stated errors, and with ``scan``
    (uncertainty.ProfileScan) the profile likelihood."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    d = pb.window
    scale = math.sqrt(2 * 9.81 / d.L)
    others = [k for k in pb.observables if k != "front"] if band is not None else []
    # A panel per series besides the front; a scan fit's history is its profile, drawn
    # in its own panel.
    n = 1 + len(others) + (scan is not None) + (estimate is None)
    fig, axes = plt.subplots(1, n, figsize=(5.5 * n, 4), squeeze=False)
    axes = list(axes[0])
    ax = axes[0]
    for (t, x), th, lab in ((h0, theta0, "before"), (h1, theta1, "after")):
        ax.plot(
            (np.asarray(t) + th["t0"]) * scale,
            np.asarray(x) / d.L,
            label=f"{lab}: C_S={th['cs']:.3f}, eps={th['eps']:.2f}, t0={th['t0'] * 1e3:.1f} ms",
        )
    ax.plot(d.T, d.Z, "ko", label=d.name)
    ax.set_xlabel("T = t sqrt(2g/L)")
    ax.set_ylabel("Z = x/L")
    ax.set_title("surge front")
    if band is not None:
        from calibrate.likelihood import series
        from jaxsph.gauges import UNITS

        t, hist = band
        tt = np.asarray(t) + theta1["t0"]
        gauges = {g.name: g for g in pb.scene.gauges}
        for s, h in zip(series(pb), hist, strict=True):
            y = np.asarray(h) / s.scale
            m, sd = y.mean(0), (y.std(0, ddof=1) if len(y) > 1 else 0 * y[0])
            front = s.kind == "front"
            cx = ax if front else axes[1 + others.index(s.label)]
            ts = {"front": scale, "height": math.sqrt(9.81 / d.L)}.get(s.kind, 1.0)
            cx.fill_between(tt * ts, m - sd, m + sd, alpha=0.3, color="C2",
                            label=f"ensemble mean +- sd ({len(y)} members)")  # fmt: skip
            cx.errorbar(s.t * ts, s.y, yerr=s.sd, fmt="none", ecolor="k", lw=0.8)
            if not front:
                cx.plot(tt * ts, m, color="C2")
                cx.plot(s.t * ts, s.y, "ko", ms=4, label=d.name)
                if s.kind == "height":
                    cx.set_xlabel("tau = t sqrt(g/a)")
                    cx.set_ylabel("H = h / (n^2 a)")
                    cx.set_title("residual column height")
                else:
                    g = gauges[s.name]
                    cx.set_xlabel("t (s)")
                    cx.set_ylabel(f"{s.name} ({UNITS[g.kind]})")
                    cx.set_title(f"gauge {s.name}: {g.kind}")
                cx.legend(fontsize=8)
    ax.legend(fontsize=8)
    if scan is not None:
        px = axes[1 + len(others)]
        order = np.argsort(scan.cs)
        b = 1.0 if estimate is None else estimate.birge
        f = scan.nll / b
        px.plot(scan.cs[order], (f - f.min())[order], "o-", ms=4,
                label="scan (t0 profiled)" + (f", NLL / {b:.1f}" if b > 1 else ""))  # fmt: skip
        px.axhline(0.5, color="k", lw=0.8, ls="--")
        if estimate is not None:
            from calibrate.uncertainty import smoothed_profile

            g, fg = smoothed_profile(scan, estimate)
            fg = fg - f.min()
            px.plot(g, fg, "C3", label=f"degree-{estimate.degree} fit")
            px.axvspan(estimate.cs - estimate.cs_std, estimate.cs + estimate.cs_std,
                       color="C3", alpha=0.15, label="C_S +- sigma")  # fmt: skip
            top = float(np.max(fg))
            px.set_ylim(-1, min(3 * SMOOTH_PLOT, max(5.0, 1.1 * top)))
            px.legend(fontsize=8)
        px.set_xlabel("C_S")
        px.set_ylabel("profile NLL - min (t0 profiled)")
        px.set_title("profile likelihood (dashed: 1 sigma)")
    if estimate is None:
        bx = axes[-1]
        losses = [h["loss"] for h in history]
        (bx.plot if pb.likelihood else bx.semilogy)(losses, "o-")
        bx.set_xlabel("iteration")
        bx.set_ylabel("NLL" if pb.likelihood else "loss (mean squared dZ)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def cmd_profile(a) -> int:
    import numpy as np

    from calibrate.fit import profile

    if a.param not in FIT_PARAMS:
        raise UsageError(f"--param must be cs, eps or t0, not {a.param!r}")
    values = [float(v) for v in a.values.split(",")]  # finite: checked by _number_list()
    if a.param in ("cs", "eps") and min(values) < 0:
        raise UsageError(f"--values of {a.param} must be >= 0, not {min(values):g}")
    if a.best_t0 and a.param == "t0":
        raise UsageError("--best-t0 profiles t0 out; choose --param cs or eps")
    _check_outputs(a)
    pb = dataclasses.replace(problem_from_args(a), profile_t0=a.best_t0)
    losses, grads, shifts = profile(pb, a.param, np.asarray(values), grad=not a.no_grad)
    print(f"{a.param:>8s}  {'loss':>12s}  {'dloss/d' + a.param:>14s}  {'t0 (ms)':>8s}")
    for v, l, g, s in zip(values, losses, grads, shifts, strict=True):
        print(f"{v:8.4f}  {l:12.5e}  {'-' if a.no_grad else f'{g:+.5e}':>14s}  {1e3 * s:8.2f}")
    _write_json(
        a.json,
        {
            "param": a.param,
            "values": values,
            "loss": losses.tolist(),
            "grad": None if a.no_grad else grads.tolist(),
            "t0_profiled": a.best_t0,
            "t0": shifts.tolist(),
        },
    )
    if a.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 4))
        ax.plot(values, losses, "o-", label="loss")
        dv = 0.3 * (max(values) - min(values)) / max(len(values), 2)
        for v, l, g in zip(values, losses, grads, strict=True):
            if not a.no_grad:
                ax.plot([v - dv, v + dv], [l - g * dv, l + g * dv], "r-", lw=1)
        ax.set_xlabel(a.param)
        ax.set_ylabel("loss (mean squared dZ)")
        ax.set_title("loss landscape" + ("" if a.no_grad else "; red: local gradient"))
        fig.tight_layout()
        fig.savefig(a.plot, dpi=100)
    return 0


def cmd_eddy(a) -> int:
    from calibrate import eddy
    from calibrate.loss import Problem
    from jaxsph.scenes import dam_break

    if a.model != "les":
        raise UsageError(f"eddy reports the les model's eddy viscosity: --model {a.model} has none")
    lo, hi = SCAN_CS
    if not lo <= a.cs <= hi:
        raise UsageError(f"--cs {a.cs:g}: C_S must lie in [{lo}, {hi}]")
    nus = [] if a.nu is None else [float(v) for v in a.nu.split(",")]
    if any(v <= 0 for v in nus):
        raise UsageError(f"--nu {a.nu}: each viscosity must be positive (m^2/s)")
    _check_outputs(a)
    d = load_data(a)
    overrides = model_args(a)

    def scene(model, params):
        ph = {k: v for k, v in (overrides or {}).items() if model == "les" or k != "wall_shear"}
        sc = dam_break(dim=a.dim, nx=a.nx, model=model, column_width=d.L, dt=a.dt,
                       precision=a.precision, physics_overrides=ph or None,
                       stabilise=a.stabilise, params=params)  # fmt: skip
        try:
            check_dt(sc, a.dt)
        except UsageError as e:
            raise UsageError(f"{e} of the {model} run at " + ", ".join(
                f"{k} {v:g}" for k, v in params.items())) from None  # fmt: skip
        return sc

    t_last = Problem(scene=None, data=d).t_last  # the window's end needs no scene
    if a.save_every > t_last:
        raise UsageError(f"--save-every {a.save_every:g} s is longer than the data window "
                         f"({t_last:.3g} s)")  # fmt: skip
    t_end = a.save_every * math.ceil(round((t_last + 0.005) / a.save_every, 9))  # whole frames
    les = scene("les", {"cs": a.cs})
    constant = [scene("xsph", {"nu": nu}) for nu in nus]  # a --dt too large: refused now
    c = les.config
    delta = eddy.filter_width(les)
    print(f"les at C_S {a.cs:g}: {a.dim}D, nx {a.nx}, {c.n_fluid} fluid particles, dt "
          f"{c.dt:.3g} s, to {t_end:.3g} s; {a.members} member(s) jittered by {a.jitter:g} "
          f"dx (seed {a.seed}); Delta = {delta * 100:.3g} cm, C_S Delta = "
          f"{eddy.smagorinsky_length(les) * 100:.4g} cm")  # fmt: skip

    def save(out):  # after every scene's members, so an interrupt keeps what ran
        _write_json(a.json, dict(out, nx=a.nx, precision=a.precision))

    eddy.report(les, dict(zip(nus, constant, strict=True)), d, t_end=t_end,
                save_every=a.save_every, members=a.members, jitter=a.jitter, seed=a.seed,
                save=save)  # fmt: skip
    return 0


def main(argv=None) -> int:
    if argv is None:  # the command line, not a caller's process: split the members
        use_every_core()  # over the cores
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    # No subcommand: the options are fit's (bare ``calibrate`` is the default fit).
    if not argv or (argv[0].startswith("-") and argv[0] not in ("-h", "--help", "--version")):
        argv = ["fit", *argv]
    try:
        a = parser.parse_args(argv)
        commands = {"fit": cmd_fit, "gradcheck": cmd_gradcheck, "profile": cmd_profile,
                    "eddy": cmd_eddy}  # fmt: skip
        return commands[a.command](a)
    except (UsageError, ValueError) as e:
        print(f"calibrate: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except SimulationError as e:  # e.g. clumping while the neighbour capacity is grown
        print(f"calibrate: {e}", file=sys.stderr)
        return EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main())
