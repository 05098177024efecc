"""``python -m jaxsph.stability``: the hard-case matrix, run and written as it goes.

Each case runs the forward driver (jaxsph.driver.simulate) with a frame every
``--frame-every`` seconds and checks the frames on the host:

* ``still``: a tank of still water (scenes.hydrostatic) for 10 s. Bars: max |v| <
  0.01 sqrt(g H0) at every frame, bed pressure within 1 % of rho0 g H0 (a least-squares
  line p(y) through the middle half of the tank, extrapolated to the bed), and no
  particle outside the tank.
* ``dam``: the dam break (scenes.dam_break) to 10 s. Reported: no NaN and no particle
  outside (the driver stops a run otherwise), the sloshing's kinetic energy at the
  end against its peak, and the energy budget: kinetic + potential + the elastic
  energy of the Tait equation of state, whose total must never increase (the terms
  only dissipate) by more than ENERGY_TOL of itself; the largest rise between frames
  is reported.

Every case is a row of a JSON file, rewritten after each case, and of a Markdown
table; an interrupted matrix keeps the rows it finished. Rows that raise
SimulationError are rows too (their ``error`` says where the run stopped).
``--glance FILES`` runs nothing: it prints the settled still tanks of row files as
the tables at a glance of docs/stability.md (glance_markdown).

With ``--runs DIR`` each case also writes its frames into its own HDF5 file in DIR
(case_path: a name that says the case, and a hash of all of it) as it runs, and the
row is computed from that file. Run the same command again after an interrupt, even
a SIGKILL, and each case goes on from the last complete frame of its file
(io.Writer.resume) or, if its file is complete, only reads it: the frames, and so
the row, are those of an uninterrupted run. Its ``wall_s`` adds up the parts (each
to its last frame), ``parts`` counts those that wrote a frame (a pass that only reads
a complete file is none). A settled still tank reads its settled start from the
file's first frame on each part after the first (packing.settle's ``reuse``).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import sys
import time

import numpy as np

from jaxsph.cli import HelpFormatter, UsageError, check_folder
from jaxsph.packing import DEFAULT_DENSITIES, DENSITIES, UNRECORDED_DENSITIES
from jaxsph.scenes import base
from jaxsph.state import preset

#: The still-tank bars (docs/stability.md).
V_BAR = 0.01  # max |v| / sqrt(g H0)
P_BAR = 0.01  # |bed pressure / (rho0 g H0) - 1|
#: A rise of the total energy between frames counts only above this fraction of the
#: total: the rounding of float32 positions in the potential energy is about 1e-6 of it.
ENERGY_TOL = 1e-5
#: A dam break's water at its last frame: its mean height within this fraction of
#: the same particles' lying flat at their initial spacing (flat_ratio).
VOLUME_BAR = 0.02

MODELS = ("sph", "xsph", "les")
#: --box: the still tank's obstacle of docs/scenes.md, in units of L: a box 0.4 L long
#: and 0.5 L high on the bed at x = 0.8 L, off the tank's middle (4 x 5 dx at nx = 10).
BOX = (((0.8, 0.0), (0.4, 0.5)),)
PRECISIONS = ("float32", "float64")  # the default; --precisions takes any of base.PRECISIONS


def cases(*, nx=(10, 20, 40), dim3=True, models=MODELS, precisions=PRECISIONS,
          t_end: float = 10.0, scene: dict | None = None, settle_seeds: tuple = (),
          dam_models=("les",), still_scene: dict | None = None,
          dim2=True) -> list[dict]:  # fmt: skip
    """The matrix: still tanks (2D at each nx, and the 3D slab) for the given models,
    then the dam breaks (2D nx = 20 and the 3D slab) for dam_models, in each
    precision; dim2 / dim3 False leave out the 2D cases / the 3D slab's. scene: extra
    scene arguments of every case (stabilise, physics_overrides, params, dt);
    still_scene: those of the still tanks only (the obstacles of --box). settle_seeds:
    each still tank starts settled (jaxsph.packing), once per seed."""
    out = []
    for prec in precisions:
        for model in models:
            for n in nx if dim2 else ():
                out.append(dict(kind="still", dim=2, nx=n, model=model, precision=prec,
                                t_end=t_end))  # fmt: skip
            if dim3:
                out.append(dict(kind="still", dim=3, nx=20, model=model, precision=prec,
                                t_end=t_end))  # fmt: skip
    for prec in precisions:
        for model in dam_models:
            for dim in (2,) * dim2 + (3,) * dim3:
                out.append(dict(kind="dam", dim=dim, nx=20, model=model, precision=prec,
                                t_end=t_end))  # fmt: skip
    if scene or still_scene:
        only = {"still": still_scene or {}}
        out = [dict(c, scene={**(scene or {}), **only.get(c["kind"], {})}) for c in out]
    if settle_seeds:
        out = [dict(c, scene=dict(c.get("scene", {}), settle=True, settle_seed=k))
               for c in out if c["kind"] == "still" for k in settle_seeds] + [
               c for c in out if c["kind"] != "still"]  # fmt: skip
    return out


def tait_energy(config, density) -> np.ndarray:
    """Elastic energy per unit mass of the Tait EOS relative to rho0 (J/kg), (N,):
    e(rho) = int_rho0^rho p / rho'^2 drho' = B [ (rho/rho0)^(g-1) / ((g-1) rho0) + 1/rho
    - g / ((g-1) rho0) ], with g = gamma."""
    g, rho0, B = config.gamma, config.rho0, config.B
    r = np.asarray(density, float)
    return B * ((r / rho0) ** (g - 1) / ((g - 1) * rho0) + 1.0 / r - g / ((g - 1) * rho0))


def energies(config, frame) -> tuple[float, float, float]:
    """(kinetic, potential, elastic) energy of the fluid in J (per unit depth in 2D)."""
    m = config.mass
    v = np.asarray(frame["velocity"], float)
    y = np.asarray(frame["position"], float)[:, 1]
    return (0.5 * m * float(np.sum(v * v)), m * config.g * float(np.sum(y)),
            m * float(np.sum(tait_energy(config, frame["density"]))))  # fmt: skip


def _middle_half(x, length: float):
    """The particles of the middle half of a tank of this length (x: (N, d) positions),
    away from its end walls: where every bed-pressure figure here is read."""
    return np.abs(x[:, 0] - 0.5 * length) < 0.25 * length


def bed_pressure_fit(config, frame, *, H0: float, length: float) -> tuple[float, float, float]:
    """(bed pressure, its standard error, the slope): a least-squares line p(y) through
    the particles of the middle half of the tank, extrapolated to y = 0, over rho0 g H0;
    the standard error of that intercept from the scatter of the particles' pressures
    about the line, likewise; and minus the line's slope over rho0 g (1 for the
    hydrostatic gradient)."""
    from jaxsph.physics import pressure

    x = np.asarray(frame["position"], float)
    p = np.asarray(pressure(config, np.asarray(frame["density"], float)))
    mid = _middle_half(x, length)
    (slope, p_bed), cov = np.polyfit(x[mid, 1], p[mid], 1, cov=True)
    ref = config.rho0 * config.g * H0
    return float(p_bed / ref), float(np.sqrt(cov[1, 1]) / ref), float(-slope * H0 / ref)


def load_ratio(config, meta, frame) -> float:
    """The pressure of the water's lower half over the weight it carries, with no line
    fitted: the mean, over the particles of the middle half of the tank below H0 / 2,
    of p_a over the weight per unit bed area of the fluid above y_a (the particles
    higher than a, and half of those at its height). 1 where the pressure carries the
    load, as at rest in the continuum."""
    from jaxsph.physics import pressure

    x = np.asarray(frame["position"], float)
    p = np.asarray(pressure(config, np.asarray(frame["density"], float)))
    length = meta["tank_length"]
    bed = length * (meta["tank_width"] if config.dim == 3 else 1.0)
    y = np.sort(x[:, 1])
    lo, hi = np.searchsorted(y, x[:, 1], "left"), np.searchsorted(y, x[:, 1], "right")
    load = config.mass * config.g * (len(y) - hi + 0.5 * (hi - lo)) / bed
    low = _middle_half(x, length) & (x[:, 1] < 0.5 * meta["H0"])
    return float(np.mean(p[low] / load[low]))


def kernel_moments(config, walls, frame, *, H0: float, length: float) -> tuple[float, float, float]:
    """What sets the slope of a packing's pressure line at rest, from the SPH sums of
    eq. (20) over the fluid of the middle half of the tank more than 2h from the bed
    and from the highest particle (ghosts included): the means there of M_yy = sum_b
    V_a (y_b - y_a) dW_ab/dy_a (1 in the continuum) and of H0 A_y = H0 sum_b V_a
    dW_ab/dy_a (0 in the continuum; below 0 where the particles pack closer below than
    above; at mid-depth, about the share of the weight that the term 2 p_a A_y carries),
    with V_a = m / rho_a, and of the slope that the vertical force balance asks of a
    linear pressure field there, (rho_a g + 2 p_a A_y) / M_yy, over rho0 g."""
    import jax.numpy as jnp

    from jaxsph.integrate import neighbor_table
    from jaxsph.physics import partners, pressure
    from jaxsph.state import State

    x = jnp.asarray(frame["position"])
    s = State(x, jnp.zeros_like(x), jnp.asarray(frame["density"]))
    p = partners(config, s, walls, neighbor_table(config, s, walls))
    vol = (config.mass / p.rho_a)[:, None]
    a_y = np.asarray(jnp.sum(vol * p.pairs.grad_w[1], axis=1))
    m_yy = np.asarray(jnp.sum(vol * -p.pairs.r_ab[1] * p.pairs.grad_w[1], axis=1))
    xn, rho = np.asarray(x, float), np.asarray(p.rho_a, float)
    y, h = xn[:, 1], config.h
    inner = _middle_half(xn, length) & (y > 2 * h) & (y < y.max() - 2 * h)
    g = config.g
    slope = (rho * g + 2.0 * np.asarray(pressure(config, rho)) * a_y) / m_yy / (config.rho0 * g)
    return float(m_yy[inner].mean()), float(H0 * a_y[inner].mean()), float(slope[inner].mean())


def bed_pressure(config, frame, *, H0: float, length: float) -> float:
    """Bed pressure over rho0 g H0 (bed_pressure_fit's first figure)."""
    return bed_pressure_fit(config, frame, H0=H0, length=length)[0]


def flat_ratio(config, meta, frame) -> float:
    """The fluid's mean height over that of the same particles lying flat over the
    tank's bed at their initial volume dx^d each: below 1, the water has shrunk (its
    particles pack closer than their density says)."""
    bed = meta["tank_length"] * (meta["tank_width"] if config.dim == 3 else 1.0)
    flat = 0.5 * config.n_fluid * config.dx**config.dim / bed
    return float(np.mean(np.asarray(frame["position"], float)[:, 1]) / flat)


def outside(meta, frame, tol: float, obstacles=()) -> int:
    """Particles outside the tank (beyond tol of a face; driver.outside_tank) or inside
    one of the obstacles ((lo, hi) boxes, Config.obstacles) by more than tol."""
    from jaxsph.driver import as_stored, outside_tank

    x = np.asarray(frame["position"])  # its own precision places the faces
    out = outside_tank(meta, x, tol=tol)
    for lo, hi in obstacles:
        lo, hi = as_stored(x, lo), as_stored(x, hi)
        out |= np.all((x > lo + tol) & (x < hi - tol), axis=1)
    return int(out.sum())


def case_path(runs: str, case: dict, *, frame_every: float) -> str:
    """The HDF5 file of ``case`` (run with a frame every ``frame_every`` s) in the
    folder ``runs``: kind, dimension, nx, model and precision, then the first 12 hex
    digits of a sha256 of the whole case, so two cases never share a file."""
    text = json.dumps(dict(case, frame_every=frame_every), sort_keys=True, default=str)
    digest = hashlib.sha256(text.encode()).hexdigest()[:12]
    name = (f"{case['kind']}_{case['dim']}d_nx{case['nx']}_{case['model']}_"
            f"{case['precision']}_{digest}.h5")  # fmt: skip
    return os.path.join(runs, name)


class _TimedWriter:
    """An io.Writer that also stores, after each frame, the wall time the case has
    taken so far over all its parts (attribute ``matrix_wall_s``) and, from this part's
    first frame on, the parts so far with this one (``matrix_parts``): a killed part's
    time up to its last frame survives in the file, and a part that writes nothing is
    not counted. before, parts_before: the wall time and parts of the earlier parts."""

    def __init__(self, writer, before: float, parts_before: int):
        self.writer, self.before, self.start = writer, before, time.perf_counter()
        self.parts_before, self.counted = parts_before, False

    def elapsed(self) -> float:
        return self.before + time.perf_counter() - self.start

    @property
    def parts(self) -> int:
        return self.parts_before + int(self.counted)

    def count(self) -> None:
        """Count this part, once."""
        if not self.counted:
            self.counted = True
            self.writer.set_attrs(matrix_parts=self.parts)

    def add_front(self, *args, **kw) -> None:
        self.writer.add_front(*args, **kw)

    def set_attrs(self, **attrs) -> None:
        self.writer.set_attrs(**attrs)

    def add_frame(self, *args, **kw) -> None:
        self.writer.add_frame(*args, **kw)
        self.count()
        self.writer.set_attrs(matrix_wall_s=self.elapsed())


def _open_run(path: str, scene, case: dict):
    """(writer, restart or None, wall time and parts before this one) for the case's
    file: resumed where it exists, else created with the case in its attributes."""
    from jaxsph import io

    text = json.dumps(case, sort_keys=True, default=str)
    if os.path.exists(path):
        writer, start = io.Writer.resume(path, scene=scene)
        attrs = writer.f.attrs
        if attrs.get("matrix_case") != text:
            writer.close()
            raise ValueError("the file holds another case, or a run not made by this matrix")
        before = float(attrs.get("matrix_wall_s", 0.0)), int(attrs.get("matrix_parts", 0))
    else:
        attrs = io.scene_attrs(scene)
        attrs.update(t_end=case["t_end"], matrix_case=text)
        writer, start, before = io.Writer(path, scene=scene, attrs=attrs), None, (0.0, 0)
    return writer, start, before


def _frames_from(path: str) -> list[dict]:
    """The fluid's frames of a run's file, as simulate(keep_frames=True) keeps them."""
    from jaxsph import io

    run = io.read(path)
    fluid = run.kind == 0
    return [dict(t=float(run.t[i]), position=run.position[i, fluid],
                 velocity=run.velocity[i, fluid], density=run.density[i, fluid])
            for i in range(run.n_frames)]  # fmt: skip


def failed_bars(row: dict) -> list[str]:
    """The bars a still tank's row failed: "v" (max |v| / sqrt(g H0) >= V_BAR), "p" (the
    bed pressure off by P_BAR or more), "out" (a particle outside the tank), or
    ["stopped"] for a row that has no figures; [] for a row that passed."""
    if "max_v" not in row:
        return ["stopped"]
    return [name for name, bad in (("v", row["max_v"] >= V_BAR),
                                   ("p", row["max_bed_pressure_error"] >= P_BAR),
                                   ("out", row["outside_max"] > 0)) if bad]  # fmt: skip


def run_case(case: dict, *, frame_every: float = 0.1, log=None, runs: str | None = None) -> dict:
    """Run one case and return its row (the case's keys plus the measured figures).
    runs: a folder where the case's frames are written as it runs, and from which an
    interrupted case resumes (module docstring)."""
    base.enable_precision(case["precision"])
    from jaxsph.driver import SimulationError, simulate
    from jaxsph.packing import SettleError
    from jaxsph.scenes import dam_break, hydrostatic

    build = hydrostatic if case["kind"] == "still" else dam_break
    kw = {k: case[k] for k in ("dim", "nx", "model", "precision")}
    path = None if runs is None else case_path(runs, case, frame_every=frame_every)
    try:
        sc = build(**kw, **case.get("scene", {}), settle_log=log, settle_from=path)
    except SettleError as e:  # a settled start that did not settle: a failed row
        return dict(case, error=str(e), passed=False, wall_s=0.0)
    c, m = sc.config, sc.meta
    row = dict(case, n_fluid=c.n_fluid, dt=c.dt, physics=vars(c.physics).copy())
    if "settled" in m:
        row["settled"] = m["settled"]
    t0 = time.perf_counter()
    writer = start = None
    if runs is not None:
        try:
            writer, start, (before, parts) = _open_run(path, sc, case)
        except ValueError as e:  # a file of another run under the case's name
            return dict(row, error=f"cannot resume {path}: {e}", passed=False, wall_s=0.0)
        writer = _TimedWriter(writer, before, parts)
        row.update(run_file=os.path.basename(path))
    try:
        res = simulate(sc, t_end=case["t_end"], save_every=frame_every, writer=writer,
                       keep_frames=runs is None, log=log, start=start)  # fmt: skip
        frames, row["error"] = res.frames, None
        row.update(steps=res.n_steps, reruns=res.reruns, dt_ratios=res.dt_ratios.tolist())
    except SimulationError as e:
        frames, row["error"] = [], str(e)
    finally:
        row["wall_s"] = time.perf_counter() - t0 if writer is None else writer.elapsed()
        if writer is not None:
            if start is not None and row.get("steps") == start.step:  # complete: only read
                row["wall_s"] = writer.before
            else:  # this part ran, even where it stopped before its first frame
                writer.count()
            row["parts"] = writer.parts
            reruns = int(writer.writer.f.attrs.get("matrix_reruns", 0)) + row.get("reruns", 0)
            if "reruns" in row:
                row["reruns"] = reruns
            writer.writer.set_attrs(matrix_wall_s=row["wall_s"], matrix_reruns=reruns)
            writer.writer.close()
    if runs is not None and row["error"] is None:
        frames = _frames_from(path)
    if not frames:
        row["passed"] = False
        return row
    v_ref = math.sqrt(c.g * m["H0"])
    vmax = [float(np.max(np.linalg.norm(f["velocity"], axis=1))) / v_ref for f in frames]
    row["t"] = [f["t"] for f in frames]
    row["vmax_over_sqrt_gH0"] = vmax
    row["outside_max"] = max(outside(m, f, 0.0, c.obstacles) for f in frames)
    e = np.asarray([energies(c, f) for f in frames])
    total = e.sum(axis=1)
    row["energy_J"] = {"kinetic": e[:, 0].tolist(), "potential": e[:, 1].tolist(),
                       "elastic": e[:, 2].tolist()}  # fmt: skip
    row["energy_largest_rise_J"] = float(np.max(np.diff(total), initial=0.0))
    row["energy_drop_J"] = float(total[0] - total[-1])
    row["energy_rises"] = bool(row["energy_largest_rise_J"] > ENERGY_TOL * abs(total[0]))
    if case["kind"] == "still":
        pb = [bed_pressure(c, f, H0=m["H0"], length=m["tank_length"]) for f in frames[1:]]
        row["bed_pressure_over_rho_g_H0"] = pb
        _, row["bed_pressure_se_start"], row["bed_pressure_slope_start"] = bed_pressure_fit(
            c, frames[0], H0=m["H0"], length=m["tank_length"])  # fmt: skip
        row["max_v"] = max(vmax)
        row["max_bed_pressure_error"] = max(abs(p - 1.0) for p in pb)
        row["passed"] = not failed_bars(row)
    else:
        ke = e[:, 0]
        row["kinetic_end_over_peak"] = float(ke[-1] / max(ke.max(), 1e-300))
        row["volume_end"] = flat_ratio(c, m, frames[-1])
        row["passed"] = bool(row["outside_max"] == 0 and not row["energy_rises"]
                             and abs(row["volume_end"] - 1.0) < VOLUME_BAR)  # fmt: skip
    return row


def _variant(scene: dict) -> str:
    """A case's scene overrides in a few words ("preset" for none)."""
    parts = ["stabilised"] if scene.get("stabilise") else []
    if scene.get("dt"):
        parts.append(f"dt={scene['dt']:g}")
    if scene.get("obstacles"):
        parts.append("box")
    if scene.get("settle"):
        hyd = scene.get("settle_densities", UNRECORDED_DENSITIES) == "hydrostatic"
        parts.append(f"settled (seed {scene.get('settle_seed', 0)}"
                     f"{', hydrostatic densities' if hyd else ''})")  # fmt: skip
    parts += [f"{k}={v}" for k, v in {**scene.get("physics_overrides", {}),
                                      **scene.get("params", {})}.items()]  # fmt: skip
    return ", ".join(parts) or "preset"


def markdown(rows: list[dict]) -> str:
    """The rows as a Markdown table."""
    head = (
        "| case | dim | nx | model | variant | precision | t_end (s) | steps | wall (s) | "
        "max v / sqrt(gH0) | bed p error | outside | energy: largest rise / drop (J) | "
        "mean height / flat, end | passed |"
    )
    lines = [head, "|" + "---|" * 15]
    for r in rows:
        variant = _variant(r.get("scene", {}))
        if r.get("error"):
            lines.append(f"| {r['kind']} | {r['dim']} | {r['nx']} | {r['model']} | {variant} | "
                         f"{r['precision']} | {r['t_end']:g} | - | {r['wall_s']:.0f} | "
                         f"stopped: {r['error']} | | | | | no |")  # fmt: skip
            continue
        pe = r.get("max_bed_pressure_error")
        vol = r.get("volume_end")
        lines.append(
            f"| {r['kind']} | {r['dim']} | {r['nx']} | {r['model']} | {variant} | "
            f"{r['precision']} | {r['t_end']:g} | {r['steps']} | {r['wall_s']:.0f} | "
            f"{max(r['vmax_over_sqrt_gH0']):.2e} | {'-' if pe is None else f'{pe:.4f}'} | "
            f"{r['outside_max']} | {r['energy_largest_rise_J']:.3g} / "
            f"{r['energy_drop_J']:.3g} | {'-' if vol is None else f'{vol:.3f}'} | "
            f"{'yes' if r['passed'] else 'NO'} |"
        )
    return "\n".join(lines) + "\n"


def linear_rows(*, nx, models, scene: dict | None = None) -> list[dict]:
    """The fastest-growing linear mode of each still tank at its initial state
    (jaxsph.modes.linear_modes; 2D, float64). scene: extra scene arguments (stabilise,
    physics_overrides, params). The count of growing modes takes those faster than
    5 % of the fastest, and never those below 1e-9 c0 / dx (rounding)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    from jaxsph.modes import linear_modes, step_growth
    from jaxsph.scenes import hydrostatic

    rows = []
    for model in models:
        for n in nx:
            sc = hydrostatic(nx=n, model=model, precision="float64", **(scene or {}))
            t0 = time.perf_counter()
            m = linear_modes(sc)
            dx = sc.config.dx
            rows.append(dict(model=model, nx=n, variant=_variant(scene or {}), growth=m.growth,
                             frequency=float(abs(m.eigenvalues[0].imag)),
                             unstable=int(np.sum(m.eigenvalues.real > max(
                                 0.05 * m.growth, 1e-9 * sc.config.c0 / dx))),
                             peak_over_dx=(m.peak / dx).tolist(), residual=m.residual,
                             residual_at_over_dx=(m.residual_at / dx).tolist(),
                             dt=sc.config.dt, omega_max=float(np.max(np.abs(m.eigenvalues))),
                             step_growth=float(np.max(step_growth(m.eigenvalues, sc.config.dt))),
                             wall_s=time.perf_counter() - t0))  # fmt: skip
            print(linear_markdown(rows[-1:]).splitlines()[-1], flush=True)
    return rows


def linear_markdown(rows: list[dict]) -> str:
    """linear_rows as a Markdown table."""
    lines = ["| model | nx | growth (1/s) | growth per 0.1 s | frequency (rad/s) | modes growing "
             "faster than 5 % of it | where, x/dx, y/dx | max dv/dt at rest (m/s^2), where | "
             "largest abs(lambda) (rad/s) | growth under the predictor-corrector at dt (1/s) |",
             "|" + "---|" * 10]  # fmt: skip
    for r in rows:
        px, py = r["peak_over_dx"][:2]
        rx, ry = r["residual_at_over_dx"][:2]
        g = r["growth"]
        lines.append(f"| {r['model']} | {r['nx']} | {g:.2f} | {math.exp(0.1 * g):.2f} | "
                     f"{r['frequency']:.2f} | {r['unstable']} | {px:.1f}, {py:.1f} | "
                     f"{r['residual']:.3f} at {rx:.1f}, {ry:.1f} | "
                     f"{r.get('omega_max', math.nan):.0f} | "
                     f"{r.get('step_growth', math.nan):.3f} at "
                     f"{r.get('dt', math.nan):g} s |")  # fmt: skip
    return "\n".join(lines) + "\n"


def packing_rows(*, nx, seeds, dim2=True, dim3=True, log=None, done=None,
                 densities=DEFAULT_DENSITIES) -> list[dict]:  # fmt: skip
    """The bed pressure at rest of each still tank's settled packing, once per seed:
    2D at each nx and the 3D slab (nx = 20), relaxed in float64 as every float64 and
    mixed tank of the matrix starts (packing.settle, with its ``densities``; one
    packing serves every model).
    Each row: bed_pressure_fit's figures at the start, load_ratio's, the depth (twice
    the mean height of the particles) over H0, kernel_moments' figures, and the wall
    time of the relaxation and the figures. done: called with the rows so far after
    each packing."""
    from jaxsph.scenes import hydrostatic

    base.enable_precision("float64")
    rows = []
    for dim, n in [(2, k) for k in nx if dim2] + [(3, 20)] * dim3:
        for seed in seeds:
            t0 = time.perf_counter()
            sc = hydrostatic(dim=dim, nx=n, model="les", precision="float64", settle=True,
                             settle_seed=seed, settle_log=log,
                             settle_densities=densities)  # fmt: skip
            c, m = sc.config, sc.meta
            frame = {"position": sc.state.position, "density": sc.state.density}
            p_bed, se, slope = bed_pressure_fit(c, frame, H0=m["H0"], length=m["tank_length"])
            depth = 2.0 * float(np.mean(np.asarray(sc.state.position)[:, 1])) / m["H0"]
            m_yy, a_y, balance = kernel_moments(c, sc.walls, frame, H0=m["H0"],
                                                length=m["tank_length"])  # fmt: skip
            rows.append(dict(kind="packing", dim=dim, nx=n, seed=seed, densities=densities,
                             iterations=sc.meta["settled"]["iterations"], bed_pressure=p_bed,
                             bed_pressure_se=se, slope=slope, load_ratio=load_ratio(c, m, frame),
                             depth_over_H0=depth, moment_yy=m_yy, kernel_gradient_H0=a_y,
                             slope_balance=balance, wall_s=time.perf_counter() - t0))  # fmt: skip
            print(packing_markdown(rows[-1:]).splitlines()[2], flush=True)
            if done is not None:
                done(rows)
    return rows


def packing_markdown(rows: list[dict]) -> str:
    """packing_rows as a Markdown table, a line per packing, then one per tank: the mean
    and sample standard deviation of its seeds' bed pressures, the mean standard error
    of their fits (what the scatter of the particles alone would give the sd), the
    correlation across seeds of the bed pressure with the force balance's slope, the
    mean of load_ratio, and how many miss the bar (P_BAR)."""
    lines = ["| tank | seed | bed pressure / (rho0 g H0) | standard error of the fit | "
             "slope / (rho0 g) | pressure / load, lower half | slope of the force balance | "
             "M_yy | H0 A_y | depth / H0 | relaxation (s) |", "|" + "---|" * 11]  # fmt: skip
    tanks: dict = {}
    for r in rows:
        name = f"2D nx = {r['nx']}" if r["dim"] == 2 else f"3D slab nx = {r['nx']}"
        tanks.setdefault(name, []).append(r)
        lines.append(f"| {name} | {r['seed']} | {r['bed_pressure']:.4f} | "
                     f"{r['bed_pressure_se']:.4f} | {r['slope']:.4f} | {r['load_ratio']:.4f} | "
                     f"{r['slope_balance']:.4f} | {r['moment_yy']:.4f} | "
                     f"{r['kernel_gradient_H0']:+.4f} | {r['depth_over_H0']:.4f} | "
                     f"{r['wall_s']:.0f} |")  # fmt: skip
    lines += ["", "| tank | seeds | mean | sd | mean standard error | correlation with the "
              "force balance's slope | mean pressure / load | missing the 1 % bar |",
              "|" + "---|" * 8]  # fmt: skip
    for name, rs in tanks.items():
        pb = np.array([r["bed_pressure"] for r in rs])
        balance = [r["slope_balance"] for r in rs]
        sd = float(np.std(pb, ddof=1)) if len(pb) > 1 else math.nan
        corr = float(np.corrcoef(pb, balance)[0, 1]) if len(pb) > 2 else math.nan
        se = np.mean([r["bed_pressure_se"] for r in rs])
        miss = int(np.sum(np.abs(pb - 1.0) >= P_BAR))
        load = np.mean([r["load_ratio"] for r in rs])
        lines.append(f"| {name} | {len(pb)} | {pb.mean():.4f} | {sd:.4f} | {se:.4f} | "
                     f"{corr:.2f} | {load:.4f} | {miss} |")  # fmt: skip
    return "\n".join(lines) + "\n"


#: The tables of glance_markdown: (Physics.integrator, Physics.continuity, how the
#: start settled) and a title; a step and continuity of None is each model's preset's
#: (PRESET_SCHEME). `sph` has no XSPH, so its cells under the XSPH continuity are "-".
GLANCE = ((("pc", "particle", "continuity"), "The paper's step (`pc`) and continuity"),
          (("verlet", "particle", "continuity"), "`--integrator verlet --continuity particle`"),
          (("verlet", "xsph", "continuity"),
           "`--integrator verlet --continuity xsph`, the `xsph` and `les` presets'"),
          ((None, None, "hydrostatic"),
           "Settled with hydrostatic densities, `--settle`'s default, each model's preset "
           "(`verlet` and `--continuity xsph` in `les` and `xsph`, `pc` in `sph`)"))  # fmt: skip
PRESET_SCHEME = {m: (preset(m).integrator, preset(m).continuity) for m in ("les", "xsph", "sph")}


def _glance_key(row: dict):
    """(dim, nx, precision, scheme, model, seed) of a settled still tank run for 10 s or
    more with no override beyond the scheme, or None for any other row (a box, the
    stabilisers, another dt, Params or another Physics override). The scheme: (step,
    continuity, the settling's densities)."""
    sc = row.get("scene", {})
    plain = not (sc.get("stabilise") or sc.get("dt") or sc.get("obstacles") or sc.get("params"))
    if (row.get("kind") != "still" or not sc.get("settle") or not plain
            or set(sc.get("physics_overrides", {})) - {"integrator", "continuity"}
            or row.get("t_end", 0) < 10):  # fmt: skip
        return None
    # The Physics the row ran, or (a row stopped before it) its overrides; a row older
    # than a Physics field ran that field's default, the paper's.
    ph = row.get("physics", sc.get("physics_overrides", {}))
    scheme = (ph.get("integrator", "pc"), ph.get("continuity", "particle"),
              sc.get("settle_densities", UNRECORDED_DENSITIES))  # fmt: skip
    return (row["dim"], row["nx"], row["precision"], scheme,
            row["model"], sc.get("settle_seed", 0))  # fmt: skip


def _sci(x: float) -> str:
    """x to two figures, 2.2e-7 rather than 2.2e-07 ("stopped" for a row without one)."""
    if not math.isfinite(x):
        return "stopped"
    m, e = f"{x:.1e}".split("e")
    return f"{m}e{int(e)}"


def _glance_cell(rows: list[dict]) -> str:
    """One cell of glance_markdown from the rows of one tank, precision, scheme and
    model: seed 0's max |v| / sqrt(g H0) over 10 s (**no** with the bars it failed: v
    the velocity, p the bed pressure, out a particle outside; a time in brackets where
    it stopped early), seed 0's longest run past 10 s if there is one, then the range
    and the failures of the other seeds."""

    def ran(r):
        return r.get("stopped_at", r["t"][-1] if r.get("t") else 0.0)

    def one(r):
        if "max_v" not in r:
            return f"stopped at {ran(r):g} s **no**" if r.get("t") else "stopped **no**"
        bad = failed_bars(r)
        txt = _sci(r["max_v"]) + (f" **no**: {', '.join(bad)}" if bad else "")
        return txt + ("" if ran(r) >= r["t_end"] - 1e-9 else f" (stopped at {ran(r):g} s)")

    def furthest(rs):
        return max(reversed(rs), key=ran) if rs else None  # the later of equals

    by_seed: dict = {}
    for r in rows:
        by_seed.setdefault(r["scene"].get("settle_seed", 0), []).append(r)
    main = {k: furthest([r for r in rs if r["t_end"] == 10] or rs) for k, rs in by_seed.items()}
    txt = one(main[0]) if 0 in main else "seed 0 not run"
    longer = furthest([r for r in by_seed.get(0, []) if r["t_end"] > 10 and r is not main[0]])
    if longer is not None:
        txt += f"; to {longer['t_end']:g} s: {one(longer)}"
    elif 0 in main and main[0]["t_end"] > 10:
        txt += f" (to {main[0]['t_end']:g} s)"
    others = [main[k] for k in sorted(main) if k != 0]
    if others:
        v = [r.get("max_v", math.inf) for r in others]
        fails = [r for r in others if not r["passed"]]
        seeds = ", ".join(str(k) for k in sorted(main) if k != 0)
        span = _sci(v[0]) if len(v) == 1 else f"{_sci(min(v))} to {_sci(max(v))}"
        txt += f"; seed{'s' * (len(v) > 1)} {seeds}: {span}"
        if fails:
            failed = sorted(
                {b for r in fails for b in failed_bars(r)}, key=["v", "p", "out", "stopped"].index
            )
            txt += f", {len(fails)} **no**: {', '.join(failed)}"
    return txt


def glance_markdown(rows: list[dict]) -> str:
    """The still tanks at a glance (docs/stability.md): one table per scheme of GLANCE,
    a line per tank and precision, a column per model; the settled still tanks of
    ``rows`` run for 10 s or more with nothing but the scheme overridden. A cell
    without a row says "not run"."""
    cells: dict = {}
    for r in rows:
        key = _glance_key(r)
        if key is not None:
            cells.setdefault(key[:-1], []).append(r)
    tanks = sorted({k[:2] for k in cells})
    out = []
    for scheme, title in GLANCE:
        out += [f"{title}:", "", "| tank | precision | `les` | `xsph` | `sph` |",
                "|---|---|---|---|---|"]  # fmt: skip
        for dim, nx in tanks:
            name = f"2D nx = {nx}" if dim == 2 else f"3D slab nx = {nx}"
            for prec in ("float64", "mixed", "float32"):
                line = [name, prec]
                for model in ("les", "xsph", "sph"):
                    own = PRESET_SCHEME[model] + scheme[2:] if scheme[0] is None else scheme
                    got = cells.get((dim, nx, prec, own, model))
                    line.append("-" if model == "sph" and own[1] == "xsph"
                                else _glance_cell(got) if got else "not run")  # fmt: skip
                out.append("| " + " | ".join(line) + " |")
        out.append("")
    return "\n".join(out)


def _glance(paths: list[str]) -> int:
    """--glance: print glance_markdown of the rows in the JSON files at paths."""
    rows = []
    for path in paths:
        try:
            with open(path) as fh:
                got = json.load(fh)
        except (OSError, ValueError) as e:
            print(f"stability: --glance cannot read {path}: {e}", file=sys.stderr)
            return 2
        if not isinstance(got, list) or not all(isinstance(r, dict) for r in got):
            print(f"stability: --glance needs a list of rows in {path}", file=sys.stderr)
            return 2
        rows += got
    try:
        print(glance_markdown(rows), end="")
    except (KeyError, TypeError, IndexError) as e:
        print(f"stability: --glance: a row without its field {e}", file=sys.stderr)
        return 2
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m jaxsph.stability", formatter_class=HelpFormatter,
                                description="Run the hard-case stability matrix.")  # fmt: skip
    p.add_argument("--nx", default="10,20,40", help="2D resolutions of the still tanks")
    p.add_argument("--models", default=",".join(MODELS), help="models of the still tanks")
    p.add_argument("--dam-models", default="les", help="models of the dam breaks")
    p.add_argument("--dt", type=float, default=None,
                   help="time step of every case (s; default: the scene's)")  # fmt: skip
    p.add_argument("--precisions", default=",".join(PRECISIONS),
                   help="precisions: a comma list from float32, float64, mixed")  # fmt: skip
    p.add_argument("--kinds", default="still,dam", help="which cases: still, dam")
    p.add_argument("--no-3d", action="store_true", help="leave out the 3D slab")
    p.add_argument("--no-2d", action="store_true",
                   help="leave out the 2D cases: the 3D slab's only")  # fmt: skip
    p.add_argument("--linear", action="store_true",
                   help="instead of running, the fastest-growing linear mode of each 2D still "
                   "tank at rest (jaxsph.modes; float64; --nx up to 24; --stabilise, "
                   "--physics and --params apply)")  # fmt: skip
    p.add_argument("--t-end", type=float, default=10.0, help="simulated time per case (s)")
    p.add_argument("--frame-every", type=float, default=0.1, help="frame interval (s)")
    p.add_argument("--stabilise", action="store_true", help="xsph and les with the stabilisers")
    p.add_argument("--box", action="store_true",
                   help="each still tank with a box on its bed (stability.BOX; nx a multiple "
                   "of 10)")  # fmt: skip
    p.add_argument("--settle", default=None, metavar="SEEDS",
                   help="start each still tank settled (jaxsph.packing.settle), once per "
                   "seed of this comma-separated list; --linear takes the first")  # fmt: skip
    p.add_argument("--settle-densities", choices=DENSITIES, default=None,
                   help="with --settle: how the relaxation moves the densities, set to the "
                   "hydrostatic density at each particle's height or by continuity "
                   f"(packing.settle's densities; default: {DEFAULT_DENSITIES})")  # fmt: skip
    p.add_argument("--packing", default=None, metavar="FILE.h5",
                   help="with --settle: take the float64 relaxation of each still tank "
                   "from the first frame of this float64 or mixed run of the same tank "
                   "and seed (a file of --runs) instead of relaxing again, which takes "
                   "34 min on the 3D slab; a float32 tank is polished from it, which "
                   "makes it another packing of the seed than its own relaxation's "
                   "(packing.settle's relaxed)")  # fmt: skip
    p.add_argument(
        "--physics", default=None, help='Physics overrides as JSON, e.g. {"artificial": true}'
    )
    p.add_argument("--params", default=None, help='Params overrides as JSON, e.g. {"alpha": 0.03}')
    p.add_argument("--json", default="stability.json", help="rows, rewritten after each case")
    p.add_argument("--markdown", default=None, help="the Markdown table, rewritten likewise")
    p.add_argument("--runs", default=None, metavar="DIR",
                   help="write each case's frames into its own HDF5 file in this folder as "
                   "it runs; run the command again and an interrupted case goes on from "
                   "its last complete frame")  # fmt: skip
    p.add_argument("--glance", nargs="+", default=None, metavar="JSON",
                   help="instead of running, print the settled still tanks of these row "
                   "files at a glance: one table per scheme (docs/stability.md)")  # fmt: skip
    p.add_argument("--packings", action="store_true",
                   help="instead of running, settle each still tank in float64 once per "
                   "--settle seed and print the bed pressure of each packing at rest "
                   "(the fit and its standard error), its pressure over the load it "
                   "carries, the kernel sums that set its slope, and the mean and sd "
                   "across the seeds (docs/stability.md)")  # fmt: skip
    a = p.parse_args(argv)
    if a.glance:
        return _glance(a.glance)
    try:
        nx = tuple(int(v) for v in a.nx.split(","))
        models = tuple(a.models.split(","))
        dam_models = tuple(a.dam_models.split(","))
        precisions = tuple(a.precisions.split(","))
        kinds = set(a.kinds.split(","))
        seeds = tuple(int(v) for v in a.settle.split(",")) if a.settle else ()
        scene = {"stabilise": a.stabilise}
        if a.dt is not None:
            scene["dt"] = a.dt
        if a.physics:
            scene["physics_overrides"] = json.loads(a.physics)
        if a.params:
            scene["params"] = json.loads(a.params)
    except ValueError as e:
        print(f"stability: --nx, --settle, --physics or --params is malformed: {e}",
              file=sys.stderr)  # fmt: skip
        return 2
    bad = [x for x in models + dam_models if x not in MODELS]
    bad += [x for x in precisions if x not in base.PRECISIONS]
    bad += [k for k in kinds if k not in ("still", "dam")] + [k for k in seeds if k < 0]
    if bad or not (a.t_end > 0 and a.frame_every > 0 and (a.dt is None or 0 < a.dt < a.t_end)):
        print(f"stability: bad choice {bad or 't-end/frame-every/dt'}", file=sys.stderr)
        return 2
    if a.settle_densities is not None and not seeds:
        print("stability: --settle-densities needs --settle SEEDS", file=sys.stderr)
        return 2
    a.settle_densities = a.settle_densities or DEFAULT_DENSITIES
    try:
        check_folder(a.runs, option="--runs")
    except UsageError as e:
        print(f"stability: {e}", file=sys.stderr)
        return 2
    if a.packing is not None:
        why = _packing_problem(a.packing, seeds=seeds, dims=(2,) * (not a.no_2d)
                               + (3,) * (not a.no_3d), nx=nx,
                               densities=a.settle_densities)  # fmt: skip
        if why:
            print(f"stability: --packing {a.packing}: {why}", file=sys.stderr)
            return 2
    if a.runs is not None:
        os.makedirs(a.runs, exist_ok=True)
    still = {"obstacles": BOX} if a.box else {}
    if seeds:  # every row records its densities
        still["settle_densities"] = a.settle_densities
    if a.packing is not None:
        still["settle_relaxed"] = a.packing
    if a.box and any(n % 10 for n in nx):
        print(f"stability: --box needs each --nx a multiple of 10, not {a.nx}", file=sys.stderr)
        return 2
    if a.linear:
        from jaxsph.modes import MAX_UNKNOWNS, unknowns

        big = [n for n in nx if unknowns(2 * n * n, 2) > MAX_UNKNOWNS]
        if big:
            print(f"stability: --linear takes nx up to {int(math.sqrt(MAX_UNKNOWNS / 10))} "
                  f"(at most {MAX_UNKNOWNS} unknowns), not {big}", file=sys.stderr)  # fmt: skip
            return 2
        if seeds:
            scene.update(settle=True, settle_seed=seeds[0])
        scene.update(still)
        _write(a, linear_rows(nx=nx, models=models, scene=scene), linear_markdown)
        return 0
    if a.no_2d and a.no_3d:
        print("stability: --no-2d and --no-3d leave no case", file=sys.stderr)
        return 2
    if a.packings:
        if not seeds:
            print("stability: --packings needs --settle SEEDS", file=sys.stderr)
            return 2
        packing_rows(nx=nx, seeds=seeds, dim2=not a.no_2d, dim3=not a.no_3d,
                     log=lambda s: print("  " + s, flush=True), densities=a.settle_densities,
                     done=lambda rows: _write(a, rows, packing_markdown))  # fmt: skip
        return 0
    todo = [c for c in cases(nx=nx, dim2=not a.no_2d, dim3=not a.no_3d, models=models,
                             precisions=precisions, t_end=a.t_end, scene=scene,
                             settle_seeds=seeds, dam_models=dam_models, still_scene=still)
            if c["kind"] in kinds]  # fmt: skip
    rows = []
    for case in todo:
        print(f"== {case}", flush=True)
        row = run_case(case, frame_every=a.frame_every, runs=a.runs,
                       log=lambda s: print("  " + s, flush=True))  # fmt: skip
        rows.append(row)
        print(markdown([row]).splitlines()[-1], flush=True)
        _write(a, rows, markdown)
    return 0


def _packing_problem(path: str, *, seeds, dims, nx, densities: str) -> str | None:
    """Why the run file ``path`` cannot give --packing's float64 relaxation to the still
    tanks of dims (2: each of nx; 3: the slab) settled with ``seeds``, or None."""
    from jaxsph import io
    from jaxsph.packing import JITTER, start_problem
    from jaxsph.scenes.dam_break import KOSHIZUKA_L

    if len(seeds) != 1:
        return "give one seed with --settle"
    tanks = {(d, n) for d in dims for n in (nx if d == 2 else (20,))}
    start = io.settled_start(path)
    if start is None:
        return "not a run file that records a settled start in a complete first frame"
    try:
        a = start.attrs
        scene, dim = str(a["scene"]), int(a["dim"])
        n = round(float(a["L"]) / float(a["dx"]))
        plain = abs(float(a["L"]) - KOSHIZUKA_L) < 1e-12 and str(a["walls"]) == "mirror"
    except KeyError as e:
        return f"a run file without its attribute {e}"
    if scene != "hydrostatic" or start.position.dtype != np.float64:
        return f"a {start.position.dtype} {scene} run; give a float64 or mixed still tank"
    if not plain:
        return f"its tank is not the matrix's (column width {KOSHIZUKA_L} m, mirror walls)"
    if tanks != {(dim, n)} or start.fields.get("seed") != seeds[0]:
        return (f"its tank is {dim}D nx = {n} settled with seed {start.fields.get('seed')}, "
                f"the matrix's {', '.join(f'{d}D nx = {k}' for d, k in sorted(tanks))} with "
                f"seed {seeds[0]} (use --nx and --no-2d or --no-3d)")  # fmt: skip
    return start_problem(start, jitter=JITTER, seed=seeds[0], float64=True, densities=densities)


def _write(a, rows: list[dict], table) -> None:
    """The rows as JSON (--json) and as the Markdown ``table(rows)`` (--markdown)."""
    from jaxsph.io import write_json

    write_json(a.json, rows, indent=1)
    if a.markdown:
        with open(a.markdown, "w") as fh:
            fh.write(table(rows))


if __name__ == "__main__":
    sys.exit(main())
