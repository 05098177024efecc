"""Command line: ``jaxsph run SCENE ...``, ``jaxsph scenes``, ``jaxsph bench``.

Bad input: one line on stderr, exit code 2, before anything is simulated or written.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys

from jaxsph.packing import DEFAULT_DENSITIES, DENSITIES, UNRECORDED_DENSITIES, SettleError
from jaxsph.scenes.base import PRECISIONS, enable_precision

EXIT_BAD_INPUT = 2
EXIT_FAILED = 3
#: The walls the command lines accept (jaxsph.state.MODELS holds the models,
#: jaxsph.scenes.base.PRECISIONS the precisions).
WALLS = ("mirror", "particles")


class UsageError(Exception):
    pass


def use_every_core() -> None:
    """Give XLA's CPU platform one device per core (unless XLA_FLAGS already sets a
    count), so that the members of an ensemble run side by side on the cores
    (jaxsph.ensemble.member_mesh); a single run keeps using one device. Only for a
    command line: it must be set before JAX first creates its CPU backend, and a
    library must not force it on its importer."""
    flags = os.environ.get("XLA_FLAGS", "")
    cores = os.cpu_count() or 1
    if cores > 1 and "xla_force_host_platform_device_count" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={cores}".strip()


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """--help shows each option's default, except where there is none to show (None,
    a flag that is off) or the help text already says it."""

    def _get_help_string(self, action):
        text = action.help or ""
        off = action.default is None or action.default is False
        if off or action.default == argparse.SUPPRESS or "default" in text:
            return text
        return super()._get_help_string(action)


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message):  # one line, exit 2, no usage dump
        if message.endswith(": expected one argument"):
            # argparse reads a value such as -0.1,0.2 as an option, not as a value.
            option = message.removeprefix("argument ").split(":")[0].split("/")[0]
            message += f" (missing, or it starts with '-': then write {option}=VALUE)"
        raise UsageError(message)


def _number(name: str, *, strict: bool):
    """argparse type: a finite number > 0 (strict) or >= 0, with a one-line error."""

    def parse(s):
        v = _finite(name)(s)
        if v < 0 or (strict and v == 0):
            raise argparse.ArgumentTypeError(
                f"{name} must be {'positive' if strict else '>= 0'}, not {s}"
            )
        return v

    return parse


def _positive(name):
    return _number(name, strict=True)


def _nonneg(name):
    return _number(name, strict=False)


def _finite(name):
    """argparse type: any finite number (not nan, not inf), with a one-line error."""

    def parse(s):
        try:
            v = float(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, not {s!r}") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"{name} must be a finite number, not {s}")
        return v

    return parse


def _count(name: str, *, minimum: int):
    """argparse type: a whole number >= minimum, with a one-line error."""

    def parse(s):
        try:
            v = int(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a whole number, not {s!r}") from None
        if v < minimum:
            raise argparse.ArgumentTypeError(f"{name} must be at least {minimum}, not {v}")
        return v

    return parse


def check_output(path: str | None, *, option: str, suffixes: tuple[str, ...] = ()) -> None:
    """UsageError naming ``option`` unless ``path`` (None: no output) can be created:
    not a folder, its folder exists and is writable, and it ends in one of ``suffixes``
    (any ending where empty). Checked before a run, so a bad path costs no work."""
    if path is None:
        return
    folder = os.path.dirname(os.path.abspath(path))
    if os.path.isdir(path):
        raise UsageError(f"{option} {path} is a folder; give a file name")
    if suffixes and not path.lower().endswith(suffixes):
        raise UsageError(f"{option} {path} must end in {' or '.join(suffixes)}")
    if not os.path.isdir(folder):
        raise UsageError(f"{option} {path}: the folder {folder} does not exist")
    if not os.access(folder, os.W_OK):
        raise UsageError(f"{option} {path}: the folder {folder} is not writable")


def check_folder(path: str | None, *, option: str) -> None:
    """UsageError naming ``option`` unless ``path`` (None: no folder) is a writable
    folder, or a folder that can be made: not a file, and its parent exists and is
    writable. Checked before a run, so a bad folder costs no work."""
    if path is None:
        return
    if os.path.exists(path) and not os.path.isdir(path):
        raise UsageError(f"{option} {path} is a file; give a folder")
    if not os.path.isdir(path):
        check_output(path, option=option)
    elif not os.access(path, os.W_OK):
        raise UsageError(f"{option} {path}: the folder is not writable")


def check_plot(path: str | None, *, option: str = "--plot") -> None:
    """check_output for a figure: an ending that matplotlib can write (png, pdf, svg ...)."""
    if path is None:
        return
    from matplotlib.backend_bases import FigureCanvasBase

    kinds = tuple(f".{k}" for k in FigureCanvasBase.get_supported_filetypes())
    check_output(path, option=option, suffixes=kinds)


def add_model_args(p, *, precision: str, precisions=PRECISIONS) -> None:
    """The options that choose the model, shared by ``jaxsph run`` and ``calibrate``;
    model_args checks them."""
    from jaxsph.state import CONTINUITY, INTEGRATOR, MODELS

    p.add_argument(
        "--dim", type=int, choices=(2, 3), default=2, help="2D, or 3D (the paper's slab)"
    )
    p.add_argument(
        "--model",
        choices=MODELS,
        default="les",
        help="sph: artificial viscosity (Monaghan); xsph: laminar viscosity and XSPH; "
        "les: xsph plus the Smagorinsky eddy viscosity (the paper's model)",
    )
    p.add_argument(
        "--stabilise",
        action="store_true",
        help="xsph and les with a small artificial viscosity (alpha 0.05) and density "
        "diffusion, which delay still water's departure from rest (not the paper's "
        "equations; docs/stability.md)",
    )
    p.add_argument(
        "--wall-shear",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="eq. 27's velocity gradient sees the tank faces as no-slip walls "
        "(default: on for --model les with mirror walls)",
    )
    p.add_argument(
        "--continuity",
        choices=CONTINUITY,
        default=None,
        help="the velocity in the continuity equation: particle (the paper's) or xsph, "
        "the one the particles move at, so that the density follows them (default: xsph "
        "for --model xsph and les, particle for sph; docs/stability.md)",
    )
    p.add_argument(
        "--integrator",
        choices=INTEGRATOR,
        default=None,
        help="the time step: pc, the paper's predictor-corrector (the default of --model "
        "sph), or verlet, the same two rate evaluations as a position-Verlet step, which "
        "does not amplify undamped sound waves (the default of --model xsph and les; "
        "docs/stability.md)",
    )
    p.add_argument(
        "--precision",
        choices=precisions,
        default=precision,
        help="floating-point precision"
        + (
            "; mixed: float32 arithmetic over positions and densities held in float64, so "
            "that the small steps of water near rest are not rounded away (docs/stability.md)"
            if "mixed" in precisions
            else ""
        ),
    )


def model_args(a, walls: str | None = None) -> dict | None:
    """Check add_model_args' options (UsageError names the first bad one), switch on
    float64 where asked, and return the scene's physics_overrides. walls: the --walls
    choice, where the command has one (None: always mirror walls)."""
    from jaxsph.state import MODELS

    if a.dim not in (2, 3):
        raise UsageError(f"--dim must be 2 or 3, not {a.dim}")
    if a.model not in MODELS:
        raise UsageError(f"unknown model {a.model!r}; choose {', '.join(MODELS)}")
    if a.precision not in PRECISIONS:
        raise UsageError(f"--precision must be one of {', '.join(PRECISIONS)}, not {a.precision!r}")
    if a.wall_shear and (a.model != "les" or walls not in (None, "mirror")):
        need = "--model les" if walls is None else "--model les and --walls mirror"
        raise UsageError(f"--wall-shear acts on the eddy viscosity at mirror walls: needs {need}")
    if a.continuity == "xsph" and a.model == "sph":
        raise UsageError("--continuity xsph uses the XSPH velocity: needs --model xsph or les")
    enable_precision(a.precision)
    overrides = {k: v for k, v in (("wall_shear", a.wall_shear), ("continuity", a.continuity),
                                   ("integrator", a.integrator)) if v is not None}  # fmt: skip
    return overrides or None


def check_dt(scene, dt: float | None) -> None:
    """UsageError where a given --dt is above the scene's stability limit at rest."""
    from jaxsph.integrate import stable_dt

    limit = min(stable_dt(scene.config, scene.params))
    if dt is not None and dt > limit:
        raise UsageError(f"--dt {dt:g} s is above the stability limit {limit:.3g} s")


def dt_help() -> str:
    """The help text of --dt: the scenes' default step."""
    from jaxsph.scenes.base import DT_FRACTION

    return (
        f"time step in s (default: 1e-4 s, or {DT_FRACTION:g} of the stability limit at "
        "rest where that is smaller)"
    )


def add_version(p) -> None:
    """--version: the program's name and jaxsph.__version__."""
    from jaxsph import __version__

    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")


def param_default(name: str) -> float:
    """The paper's default of a Params field (jaxsph.state.make_params' signature)."""
    import inspect

    from jaxsph.state import make_params

    return inspect.signature(make_params).parameters[name].default


def _scene_name(s: str) -> str:
    """argparse type of ``jaxsph run``'s SCENE: a built-in scene or a .toml case file."""
    from jaxsph.scenes import SCENES

    if s in SCENES or is_case_file(s):
        return s
    raise argparse.ArgumentTypeError(
        f"invalid choice: {s!r} (choose from {', '.join(SCENES)}, or a case file FILE.toml)"
    )


def is_case_file(scene: str | None) -> bool:
    return scene is not None and scene.lower().endswith(".toml")


def build_parser() -> argparse.ArgumentParser:
    from jaxsph.scenes import KOSHIZUKA_L, SCENES

    p = _Parser(prog="jaxsph", description="Differentiable SPH (Ikenaga & Nakayama 2009).")
    add_version(p)
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    r = sub.add_parser(
        "run",
        help="run a scene and write an HDF5 file",
        description="Run a scene forward and write its frames and front to an HDF5 file "
        "(with an XDMF file beside it for ParaView). Defaults suit a forward run: "
        "float32 and nx 20; calibrate defaults to float64 and nx 10, for gradients.",
    )
    r.add_argument(
        "scene",
        nargs="?",
        type=_scene_name,
        metavar="SCENE",
        help=f"the case to run: {', '.join(SCENES)}, or a case file FILE.toml (which then "
        "sets the model, resolution and times; docs/scenes.md); 'jaxsph scenes' lists "
        "them",
    )
    add_model_args(r, precision="float32")
    g = r.add_mutually_exclusive_group()
    g.add_argument(
        "--nx",
        type=_count("nx", minimum=2),
        default=None,
        metavar="N",
        help="fluid particles across the column (default: 20, so dx = L / 20)",
    )
    g.add_argument(
        "--dx", type=_positive("dx"), default=None, metavar="M", help="particle spacing (m)"
    )
    r.add_argument(
        "--column-width",
        type=_positive("column width"),
        default=None,
        metavar="M",
        help=f"column width L in m (default: {KOSHIZUKA_L:g}, Koshizuka & Oka)",
    )
    r.add_argument(
        "--t-end", type=_positive("t-end"), default=1.0, metavar="S", help="end time (s)"
    )
    r.add_argument(
        "--dt",
        type=_positive("dt"),
        default=None,
        metavar="S",
        help=dt_help(),
    )
    r.add_argument(
        "--cs",
        type=_nonneg("cs"),
        default=None,
        metavar="C_S",
        help=f"Smagorinsky constant C_S, --model les (default: {param_default('cs'):g})",
    )
    r.add_argument(
        "--eps",
        type=_nonneg("eps"),
        default=None,
        metavar="EPS",
        help=f"XSPH epsilon, --model xsph and les (default: {param_default('eps'):g})",
    )
    r.add_argument(
        "--save-every",
        type=_positive("save-every"),
        default=0.02,
        metavar="S",
        help="frame interval (s), at most --t-end",
    )
    r.add_argument(
        "--walls",
        choices=WALLS,
        default="mirror",
        help="mirror: ghost pressure plus wall particles; particles: Monaghan-Kajtar wall "
        "particles alone",
    )
    r.add_argument(
        "--settle",
        action="store_true",
        help="hydrostatic only: start from a stable equilibrium (jaxsph.packing.settle) "
        "instead of the square lattice, which leaves rest under its own weight "
        "(docs/stability.md)",
    )
    r.add_argument(
        "--settle-seed",
        type=_count("settle-seed", minimum=0),
        default=0,
        metavar="S",
        help="seed of the jitter that --settle starts from (default: 0)",
    )
    r.add_argument(
        "--settle-densities",
        choices=DENSITIES,
        default=None,
        help="how --settle moves the densities: set to the hydrostatic density at each "
        "particle's height, so that the water holds the hydrostatic pressure, or by "
        f"continuity (default: {DEFAULT_DENSITIES})",
    )
    r.add_argument("--out", metavar="FILE.h5", help="output HDF5 file (.h5 or .hdf5)")
    r.add_argument(
        "--resume",
        metavar="FILE.h5",
        help="continue the run in FILE.h5 from its last complete frame, with its options",
    )
    r.add_argument(
        "--no-progress",
        action="store_true",
        help="no progress bar, and no progress lines of --settle",
    )
    sub.add_parser(
        "scenes",
        help="list the scenes and their parameters",
        description="List the scenes 'jaxsph run' takes, with their parameters and defaults.",
    )
    gp = sub.add_parser(
        "gauges",
        help="a run's gauge series: a table, a CSV file, a figure",
        description="Print a run file's gauges (kind, position, first, last, extremes), and "
        "write their series as CSV columns beside t and as a figure, one panel per kind.",
    )
    gp.add_argument("file", metavar="FILE.h5", help="a file written by 'jaxsph run'")
    gp.add_argument("--csv", metavar="FILE.csv", help="write the series here")
    gp.add_argument("--plot", metavar="FILE.png", help="draw the series here")
    b = sub.add_parser(
        "bench",
        help="speed against error over a matrix of runs",
        description="Speed against error over a matrix of dam-break runs, each in its own "
        "process: 2D at nx 10, 20, 40, 80 and the 3D slab, every model, float32 and float64.",
    )
    b.add_argument(
        "--quick", action="store_true", help="the small matrix: 2D nx 10 and 20, float32"
    )
    b.add_argument(
        "--nx", default=None, metavar="LIST", help="only these 2D resolutions, e.g. 10,20"
    )
    b.add_argument(
        "--precisions",
        default=None,
        metavar="LIST",
        help="only these precisions: a comma list from float32,float64",
    )
    b.add_argument(
        "--models",
        default=None,
        metavar="LIST",
        help="only these models: a comma list from sph,xsph,les",
    )
    from jaxsph.state import CONTINUITY, INTEGRATOR

    b.add_argument(
        "--integrator",
        choices=INTEGRATOR,
        default=None,
        help="the time step of every row: pc (the paper's) or verlet (default: each "
        "model's preset, verlet for xsph and les, pc for sph)",
    )
    b.add_argument(
        "--continuity",
        choices=CONTINUITY,
        default=None,
        help="the continuity equation of every row: particle (the paper's) or xsph, which "
        "needs XSPH (default: each model's preset, xsph for xsph and les, particle for sph)",
    )
    b.add_argument(
        "--members",
        type=_count("members", minimum=2),
        default=None,
        metavar="M",
        help="instead of the matrix: one run against an ensemble of M members (2D les, "
        "--nx default 20), timed alternately in one process",
    )
    b.add_argument(
        "--mixed",
        action="store_true",
        help="instead of the matrix: precision float32 against mixed (2D les, --nx default "
        "20), timed alternately in one process",
    )
    b.add_argument(
        "--integrators",
        action="store_true",
        help="instead of the matrix: the predictor-corrector against integrator verlet (2D "
        "les float32, --nx default 20), timed alternately in one process",
    )
    b.add_argument("--json", default=None, metavar="FILE", help="write the rows as JSON here")
    b.add_argument("--markdown", default=None, metavar="FILE", help="write a Markdown table here")
    b.add_argument(
        "--plot", default=None, metavar="FILE.png", help="write the error-against-time plot here"
    )
    b.add_argument(
        "--deadline",
        type=_nonneg("deadline"),
        default=None,
        metavar="S",
        help="start no row after this many seconds; the rows not run are listed",
    )
    b.add_argument("--row", default=None, help=argparse.SUPPRESS)
    return p


def scene_listing() -> str:
    """The text of ``jaxsph scenes``: each scene's name and one-line doc, then its
    builder's keyword parameters with their defaults (inspect.signature)."""
    import inspect

    from jaxsph import casefile
    from jaxsph.scenes import SCENES

    lines = []
    for name, build in SCENES.items():
        doc = (build.__doc__ or "").strip().splitlines()
        lines.append(f"{name}: {doc[0] if doc else ''}")
        params = inspect.signature(build).parameters.values()
        lines.append("    " + ", ".join(f"{q.name}={q.default!r}" for q in params))
    lines.append("Run one with: jaxsph run SCENE --out FILE.h5 (see jaxsph run --help).")
    lines.append(f"Case files shipped in {casefile.SHIPPED_DIR} (docs/scenes.md):")
    for name in casefile.shipped():
        lines.append(f"{name}: {casefile.load(name).description}")
    lines.append("Run one with: jaxsph run FILE.toml --out FILE.h5 (a shipped one by its name).")
    return "\n".join(lines)


def _scene_from_args(a):
    """The scene the options of ``jaxsph run`` ask for (UsageError names the first bad
    one); prints the resolved settings in one line on stdout."""
    from jaxsph.scenes import KOSHIZUKA_L, SCENES

    if is_case_file(a.scene):
        return _scene_from_case(a)
    if a.scene not in SCENES:
        raise UsageError(f"unknown scene {a.scene!r}; choose one of {', '.join(SCENES)}")
    if a.walls not in WALLS:
        raise UsageError(f"--walls must be mirror or particles, not {a.walls!r}")
    if a.save_every > a.t_end:
        raise UsageError(f"--save-every {a.save_every:g} s must not exceed --t-end {a.t_end:g} s")
    overrides = model_args(a, a.walls)
    L = a.column_width or KOSHIZUKA_L
    if a.dx is not None:
        nx = int(round(L / a.dx))
        if nx < 2 or abs(nx * a.dx - L) > 1e-6 * L:
            raise UsageError(f"--dx {a.dx} must divide the column width {L} m into >= 2 cells")
    else:
        nx = 20 if a.nx is None else a.nx
    if nx < 2:
        raise UsageError(f"--nx must be at least 2, not {nx}")
    params = {k: v for k, v in (("cs", a.cs), ("eps", a.eps)) if v is not None}
    if a.settle_seed != 0 and not a.settle:
        raise UsageError("--settle-seed needs --settle")
    if a.settle_densities is not None and not a.settle:
        raise UsageError("--settle-densities needs --settle")
    if a.settle:
        a.settle_densities = a.settle_densities or DEFAULT_DENSITIES  # stored in run_args
        if a.scene != "hydrostatic":
            raise UsageError(f"--settle needs water at rest (hydrostatic), not {a.scene}")
        print("settling the water at rest (jaxsph.packing.settle) ...", flush=True)
    settle = dict(settle=True, settle_seed=a.settle_seed, settle_densities=a.settle_densities)
    settle = settle if a.settle else {}
    scene = SCENES[a.scene](
        dim=a.dim, model=a.model, nx=nx, column_width=L, precision=a.precision, params=params,
        mirror_walls=a.walls == "mirror", physics_overrides=overrides, stabilise=a.stabilise,
        settle_log=_settle_log(a), settle_from=a.resume, **settle,
    )  # fmt: skip
    check_dt(scene, a.dt)
    if a.dt is not None:
        scene = dataclasses.replace(scene, config=scene.config.replace(dt=a.dt))
    print(settings_line(scene, t_end=a.t_end, save_every=a.save_every), flush=True)
    return scene


def _scene_from_case(a):
    """The scene of the case file ``a.scene`` (on --resume: the case text stored in the
    run's file); the file's times and model fill ``a``. UsageError names an option of
    the command line that the file sets."""
    from jaxsph import casefile, io

    if a.resume is None:
        given = vars(a)
        defaults = vars(build_parser().parse_args(["run", a.scene]))
        for k, v in defaults.items():
            if k not in NOT_STORED and k != "scene" and given[k] != v:
                opt = "--" + k.replace("_", "-")
                raise UsageError(
                    f"{opt}: the case file {a.scene} sets the model, resolution and times; "
                    "change them in the file"
                )
        case = casefile.load(a.scene)
    else:
        case = casefile.loads(io.case_text(a.resume), source=a.scene)
    enable_precision(case.precision)
    scene = case.scene(settle_log=_settle_log(a), settle_from=a.resume)
    a.t_end, a.save_every, a.precision = case.t_end, case.save_every, case.precision
    print(settings_line(scene, t_end=a.t_end, save_every=a.save_every), flush=True)
    return scene


def settings_line(scene, *, t_end: float, save_every: float) -> str:
    """The resolved settings of a run in one line: what a rerun needs to match it."""
    c, m = scene.config, scene.meta
    prm = ", ".join(f"{k} {v:.6g}" for k, v in scene.params.as_dict().items())
    return (
        f"settings: scene {m['scene']}, model {m['model']}, dim {c.dim}, nx {m['nx']:.6g}, "
        f"L {m['L']:g} m, dx {c.dx:.6g} m, dt {c.dt:.6g} s, t_end {t_end:g} s, "
        f"save_every {save_every:g} s, {m.get('precision', scene.dtype)}, walls {m['walls']}, "
        f"wall_shear {c.physics.wall_shear}, continuity {c.physics.continuity}"
        f"{f', obstacle {c.physics.obstacle}' if c.n_solid else ''}"
        f"{', obstacle_backstop' if c.n_solid and c.physics.obstacle_backstop else ''}"
        f"{f', integrator {c.physics.integrator}' if c.physics.integrator != 'pc' else ''}"
        f"{_settled(m)}; params: {prm}"
    )


def _indented(line: str):
    """Print a progress line under the command's own lines."""
    print("  " + line, flush=True)


def _settle_log(a):
    """Where a settled start's progress lines go: the terminal, or nowhere under
    --no-progress."""
    return None if a.no_progress else _indented


def _settled(meta: dict) -> str:
    s = meta.get("settled")
    if s is None:
        return ""
    left = s.get("escapes", -1)
    saddles = f", {left} saddle{'s' * (left != 1)} left" if left > 0 else ""
    hyd = ", hydrostatic densities" if s.get("densities") == "hydrostatic" else ""
    return (f", settled (seed {s['seed']}{hyd}, {s['iterations']} iterations, largest |dv/dt| "
            f"{s['residual']:.1e} m/s^2{saddles})")  # fmt: skip


#: Options of ``jaxsph run`` that are not part of what it computes: not stored in the
#: file's run_args, and free to differ on --resume.
NOT_STORED = ("command", "out", "resume", "no_progress")


def _resume_args(a) -> str:
    """Fill ``a`` from the run_args of the file to resume, and return its path.

    An option given on the command line must agree with the file (UsageError
    otherwise); one left at its default takes the file's value. An option given at
    its default value cannot be told from one not given, so it too takes the file's.
    """
    from jaxsph import io

    path = a.resume
    try:
        # A run that did not settle has no densities, whatever its file stores.
        stored = {"settle_densities": UNRECORDED_DENSITIES, **io.run_args(path)}
        if not stored.get("settle"):
            stored["settle_densities"] = None
    except ValueError as e:
        raise UsageError(f"--resume: {e}") from None
    if a.out is not None and os.path.abspath(a.out) != os.path.abspath(path):
        raise UsageError(f"--resume appends to {path}: --out {a.out} names another file")
    defaults = vars(build_parser().parse_args(["run", "--resume", path]))
    for k, v in stored.items():
        given = getattr(a, k, defaults.get(k))
        if k in defaults and given != defaults[k] and given != v:
            opt = k if k == "scene" else "--" + k.replace("_", "-")
            was = f"with {opt} {v}" if v is not None else f"without {opt}"
            raise UsageError(f"--resume: {path} was run {was}, not {opt} {given}")
        setattr(a, k, v)
    return path


def run(a) -> int:
    from jaxsph import io
    from jaxsph.driver import SimulationError, simulate

    if a.resume is not None:
        a.out = _resume_args(a)
    elif a.scene is None or a.out is None:
        raise UsageError("run needs a scene and --out FILE.h5 (or --resume FILE.h5)")
    else:
        try:
            io.check_writable(a.out)
        except ValueError as e:
            raise UsageError(str(e)) from None
    scene = _scene_from_args(a)
    c = scene.config
    start = None
    if a.resume is not None:
        try:
            writer, start = io.Writer.resume(a.out, scene=scene)
        except ValueError as e:
            raise UsageError(f"--resume: {e}") from None
        done = 0 if start is None else start.step
        print(f"jaxsph: resuming {a.out} at step {done} (t = {done * c.dt:.4f} s)",
              file=sys.stderr)  # fmt: skip
    else:
        attrs = io.scene_attrs(scene)
        attrs.update(t_end=a.t_end)
        stored = {k: v for k, v in vars(a).items() if k not in NOT_STORED}
        attrs.update(run_args=json.dumps(stored, sort_keys=True, default=str))
        writer = io.Writer(a.out, scene=scene, attrs=attrs)
    try:
        res = simulate(
            scene,
            t_end=a.t_end,
            save_every=a.save_every,
            writer=writer,
            progress=not a.no_progress,
            log=lambda s: print(s, file=sys.stderr),
            start=start,
        )
    except SimulationError as e:
        print(f"jaxsph: {e}; {a.out} holds every frame before it", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print(f"jaxsph: interrupted; {a.out} holds every completed frame (continue it with "
              f"--resume {a.out})", file=sys.stderr)  # fmt: skip
        return 130
    finally:
        writer.close()
    print(summary(res, precision=a.precision))
    return 0


def summary(res, *, precision: str) -> str:
    import numpy as np

    from jaxsph import experiments as expdata
    from jaxsph.integrate import LIMITS

    c, m = res.scene.config, res.scene.meta
    L = m["L"]
    lines = [
        f"scene {m['scene']}  model {m['model']}  dim {c.dim}  {precision}",
        f"particles: {c.n_fluid} fluid, {c.n_wall} wall"
        + (f", {c.n_solid} obstacle" if c.n_solid else "")
        + (f", {c.n_ghost} mirror-ghost slots" if c.n_ghost else ""),
        f"steps {res.n_steps} (dt {c.dt:.3g} s, t_end {res.t_end:.4g} s)",
        f"compile {res.compile_s:.2f} s, run {res.run_s:.2f} s, "
        f"{res.particle_steps_per_s / 1e6:.3f} M fluid-particle-steps/s",
        "largest dt / step limit: "
        + ", ".join(f"{k} {r:.2f}" for k, r in zip(LIMITS, res.dt_ratios, strict=True))
        + (" (above 1: dt broke that limit)" if max(res.dt_ratios) > 1 else ""),
    ]
    for msg in res.log:
        lines.append(f"note: {msg}")
    if res.scene.gauges:
        from jaxsph.gauges import UNITS

        last = ", ".join(f"{g.name} {res.gauges[g.name][-1]:.4g} {UNITS[g.kind]}"
                         for g in res.scene.gauges)  # fmt: skip
        lines.append(f"gauges at t {res.t_end:.4g} s: {last}")
    if m["scene"] != "dam-break":
        return "\n".join(lines)
    scale = np.sqrt(2 * c.g / L)
    lines.append("front:   T = t sqrt(2g/L)    Z = x/L")
    T_end = res.t_end * scale
    for T in np.arange(0.0, T_end + 1e-9, 0.25):
        z = np.interp(T / scale, res.front_t, res.front_x) / L
        lines.append(f"  T {T:6.2f}   Z {z:6.3f}")
    for name in expdata.NAMES:
        d = expdata.load(name)
        if abs(d.L - L) < 1e-9:
            rms = expdata.front_rms(res.front_t, res.front_x, d)
            s, rms_s = expdata.best_shift_rms(res.front_t, res.front_x, d)
            lines.append(
                f"front RMS dZ vs {name}: {rms:.3f}  (best shift {s * 1e3:+.1f} ms: {rms_s:.3f})"
            )
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = build_parser()
    try:
        a = parser.parse_args(argv)
        if a.command == "run":
            check_output(a.out, option="--out", suffixes=(".h5", ".hdf5"))
            return run(a)
        if a.command == "scenes":
            print(scene_listing())
            return 0
        if a.command == "gauges":
            from jaxsph.gaugeplot import main as gauges_main

            check_output(a.csv, option="--csv", suffixes=(".csv",))
            check_plot(a.plot)
            return gauges_main(a)
        if a.command == "bench":
            from jaxsph.bench import main as bench_main

            if a.row is None:
                check_output(a.json, option="--json")
                check_output(a.markdown, option="--markdown")
                check_plot(a.plot)
            return bench_main(a)
    except (UsageError, ValueError) as e:
        print(f"jaxsph: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except SettleError as e:  # a failed computation, not bad input; nothing was written
        print(f"jaxsph: {e}", file=sys.stderr)
        return EXIT_FAILED
    return 0


if __name__ == "__main__":
    sys.exit(main())
