"""``jaxsph bench``: speed against error, measured the same way every time.

Each row of the matrix runs in its own Python process (so its peak memory and its
compile time are its own): the 2D dam break at several resolutions and the 3D slab,
for each model and precision, to ``T_END``. A row reports wall time, particle-steps
and neighbour interactions per second, peak resident memory, the front error against
Koshizuka & Oka (raw and after the best constant time shift), for small 2D rows the
cost of one calibration gradient (reverse and forward mode) over one forward run, and
its fraction of a gather microbenchmark (a jitted gather-spline-sum over the same N
and K) timed in the same process: the practical limit on this machine.
"""

from __future__ import annotations

import functools
import json
import math
import os
import platform
import subprocess
import sys
import time

T_END = 0.3
#: The float64 rows of the two largest cases (2D nx = 80, 3D) run to T_SHORT only: they
#: measure the speed of float64, whose front error the smaller rows show equals float32's.
T_SHORT = 0.05
FULL = {
    "2d_nx": (10, 20, 40, 80),
    "3d": True,
    "models": ("sph", "xsph", "les"),
    "precisions": ("float32", "float64"),
}
QUICK = {"2d_nx": (10, 20), "3d": False, "models": ("sph", "xsph", "les"),
         "precisions": ("float32",)}  # fmt: skip
GRAD_MAX_NX = {"quick": 10, "full": 20}
#: The gradients each matrix times: the quick one only the fit's default (reverse mode).
#: Forward mode took 40 of the 175 s of a quick 2D nx = 10 `les` row's gradient timing
#: (on a slow day): about 2 minutes over the quick matrix's three such rows.
GRAD_MODES = {"quick": ("reverse",), "full": ("reverse", "forward")}
#: The parameters each model's gradient is taken with respect to (terms that are off
#: are not compiled, so their parameters have no gradient).
GRAD_PARAMS = {"sph": ("alpha",), "xsph": ("eps", "nu"), "les": ("cs", "eps")}


def machine() -> dict:
    import jax

    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    dev = jax.devices()
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in dev],
        # What the rows ran on: the CPU, or the accelerator's own name (e.g. "NVIDIA
        # H100 80GB HBM3"), so a GPU row is never read as a CPU one.
        "accelerator": None if dev[0].platform == "cpu" else dev[0].device_kind,
        "python": platform.python_version(),
    }


def describe(mach: dict) -> str:
    """The machine in one line, for the Markdown report."""
    where = f"{mach['cpu']}, {mach['cores']} cores"
    if mach.get("accelerator"):
        where = f"{mach['accelerator']} ({len(mach['devices'])} device(s)), host {where}"
    return f"{where}, jax {mach['jax']} ({mach['backend']})"


def peak_device_mb() -> float | None:
    """Peak memory the first device's allocator has held, in MB; None where the backend
    keeps no such count (the CPU backend: there peak_rss_mb is the figure)."""
    import jax

    stats = jax.devices()[0].memory_stats() or {}
    peak = stats.get("peak_bytes_in_use")
    return None if peak is None else peak / 2**20


def gather_limit(n: int, k: int, *, dim: int, dtype, repeats: int = 20) -> float:
    """Interactions per second of a bare jitted gather + cubic spline + sum, (n, k)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxsph.kernel import cubic_spline

    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.uniform(0, 1, (n, dim)), dtype)
    idx = jnp.asarray(rng.integers(0, n, (n, k)), jnp.int32)
    # Sort each row: neighbours of a cell-sorted particle are close in memory.
    idx = jnp.sort(idx, axis=1)

    @jax.jit
    def f(x):
        d = x[:, None, :] - x[idx]
        r = jnp.sqrt(jnp.sum(d * d, -1) + 1e-12)
        return jnp.sum(cubic_spline(r / 0.05, 0.05, dim), axis=1)

    f(x).block_until_ready()
    t = time.perf_counter()
    for _ in range(repeats):
        y = f(x)
    y.block_until_ready()
    return n * k * repeats / (time.perf_counter() - t)


def run_row(spec: dict) -> dict:
    """One row, in this process: returns the measured figures."""
    import resource

    from jaxsph.scenes.base import enable_precision

    enable_precision(spec["precision"])
    import numpy as np

    from jaxsph import boundary
    from jaxsph import experiments as expdata
    from jaxsph.driver import simulate
    from jaxsph.integrate import neighbor_table
    from jaxsph.scenes import dam_break

    sc = dam_break(dim=spec["dim"], nx=spec["nx"], model=spec["model"],
                   precision=spec["precision"], physics_overrides=spec.get("physics"))  # fmt: skip
    c = sc.config
    res = simulate(sc, t_end=spec["t_end"], save_every=0.05)
    tab = neighbor_table(res.scene.config, res.state, sc.walls)
    points = np.asarray(boundary.extend(res.scene.config, res.state, sc.walls, tab.ghosts)[0])
    x = np.asarray(res.state.position)
    r2 = np.sum((x[:, None, :] - points[np.asarray(tab.index)]) ** 2, -1)
    within = float(np.mean(np.sum(np.asarray(tab.mask) & (r2 < (2 * c.h) ** 2), axis=1)))
    d = expdata.load("koshizuka-oka-1996")
    rms = shift = rms_s = None
    if spec["t_end"] >= T_END:
        rms = expdata.front_rms(res.front_t, res.front_x, d)
        shift, rms_s = expdata.best_shift_rms(res.front_t, res.front_x, d)
    steps = res.n_steps
    row = dict(spec)
    row.update(
        n_fluid=c.n_fluid, n_wall=c.n_wall, n_ghost=c.n_ghost, steps=steps, dt=c.dt,
        k_cap=res.scene.config.k_cap, neighbours_within_2h=within,
        # Table builds (re-run chunks included) per step kept.
        n_builds=res.n_builds, steps_per_build=steps / max(res.n_builds, 1),
        compile_s=res.compile_s, run_s=res.run_s,
        particle_steps_per_s=c.n_fluid * steps / res.run_s,
        # Two rate evaluations per step, each over every real pair within 2h.
        interactions_per_s=2 * c.n_fluid * within * steps / res.run_s,
        slots_per_s=2 * c.n_fluid * res.scene.config.k_cap * steps / res.run_s,
        front_rms_dz=rms, front_rms_dz_shifted=rms_s, best_shift_s=shift,
        # What the driver changed on the way (a capacity grown, a chunk rebuilt before
        # every step after a broken skin): each re-runs a chunk, and that time is in run_s.
        reruns=res.reruns, log=res.log,
        # The largest dt / step limit of section 3 over the run (acoustic, force,
        # viscous): above 1, dt broke that limit and the row says so in its log.
        dt_over_limit=float(max(res.dt_ratios)),
    )  # fmt: skip
    limit = gather_limit(c.n_fluid, res.scene.config.k_cap, dim=c.dim, dtype=sc.dtype)
    row["gather_limit_per_s"] = limit
    row["fraction_of_gather_limit"] = row["slots_per_s"] / limit
    row["grad_over_forward"] = row["forward_mode_over_forward"] = None
    which = spec.get("matrix", "full")
    if spec["dim"] == 2 and spec["nx"] <= GRAD_MAX_NX[which]:
        ratios = grad_ratio(sc, GRAD_PARAMS[spec["model"]], spec["t_end"], GRAD_MODES[which])
        row["grad_over_forward"] = ratios["reverse"]
        row["forward_mode_over_forward"] = ratios.get("forward")
    row["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    row["peak_device_mb"] = peak_device_mb()
    return row


def front_misfit(scene, data):
    """theta -> the mean squared Z error of the soft front (jaxsph.observables) against
    ``data`` (a jaxsph.experiments series), through the rematerialised rollout: the
    calibration's loss at t0 = 0, built from the solver's own parts. theta: a dict of
    Params fields."""
    import jax.numpy as jnp

    from jaxsph.integrate import rollout
    from jaxsph.observables import make_observer

    c = scene.config
    every = c.dt * c.rebuild_every
    n_blocks = int(math.ceil(float(data.t[-1]) / every)) + 1
    t = every * jnp.arange(1, n_blocks + 1, dtype=scene.dtype)
    t_data, z_data = jnp.asarray(data.t, scene.dtype), jnp.asarray(data.Z, scene.dtype)

    def loss(theta):
        params = scene.params._replace(**theta)
        _, xs, _ = rollout(c, params, scene.state, scene.walls, n_blocks=n_blocks,
                           observe=make_observer(0.5))  # fmt: skip
        return jnp.mean((jnp.interp(t_data, t, xs) / data.L - z_data) ** 2)

    return loss


def grad_ratio(scene, names, t_end: float, modes) -> dict:
    """Times of one front-misfit gradient (front_misfit, with respect to ``names``) in
    each of ``modes`` ("reverse": jax.grad; "forward": one JVP per name, vmapped), each
    over one forward evaluation of the misfit, by mode; each compiled ahead of time
    (lowered and compiled, not run), then run once and timed. The misfit takes the
    Koshizuka & Oka data up to the row's t_end (all of its 0.27 s at the matrix's
    0.3 s)."""
    import jax
    import jax.numpy as jnp

    from jaxsph import experiments as expdata

    loss = front_misfit(scene, expdata.load("koshizuka-oka-1996").window(t_max=t_end))
    theta = {k: getattr(scene.params, k) for k in names}

    def forward(th):
        keys = sorted(th)
        eye = jnp.eye(len(keys), dtype=scene.dtype)
        tangents = {k: eye[i] for i, k in enumerate(keys)}
        return jax.vmap(lambda tan: jax.jvp(loss, (th,), (tan,)), out_axes=(None, 0))(tangents)

    by_mode = {"reverse": jax.jit(jax.value_and_grad(loss)), "forward": jax.jit(forward)}
    fns = [jax.jit(loss)] + [by_mode[m] for m in modes]
    times = []
    for fn in fns:
        # A warm-up call would run each function once more untimed: 50 s of the 175 s
        # that this took on a quick `les` row (2D nx = 10, float32, a slow day).
        fn = fn.lower(theta).compile()
        t = time.perf_counter()
        jax.block_until_ready(fn(theta))
        times.append(time.perf_counter() - t)
    return {m: t / times[0] for m, t in zip(modes, times[1:], strict=True)}


def matrix(quick: bool, *, nx=None, precisions=None, models=None, physics=None) -> list[dict]:
    """The rows to run; nx, precisions and models (tuples) narrow the chosen matrix;
    physics (a dict of Physics overrides: integrator, continuity) goes to every row."""
    m = dict(QUICK if quick else FULL)
    for key, keep in (("2d_nx", nx), ("precisions", precisions), ("models", models)):
        if keep is not None:
            m[key] = tuple(v for v in m[key] if v in keep)
    specs = []
    name = "quick" if quick else "full"

    def t_end(dim, nx, prec):
        return T_SHORT if prec == "float64" and (dim == 3 or nx >= 80) else T_END

    for prec in m["precisions"]:
        for model in m["models"]:
            for nx in m["2d_nx"]:
                specs.append(dict(dim=2, nx=nx, model=model, precision=prec,
                                  t_end=t_end(2, nx, prec), matrix=name))  # fmt: skip
            if m["3d"]:
                specs.append(dict(dim=3, nx=20, model=model, precision=prec,
                                  t_end=t_end(3, 20, prec), matrix=name))  # fmt: skip
    if physics:
        specs = [dict(s, physics=dict(physics)) for s in specs]
    return specs


COLUMNS = [
    ("dim", "{}"), ("nx", "{}"), ("model", "{}"), ("precision", "{}"), ("n_fluid", "{}"),
    ("t_end", "{}"), ("steps", "{}"), ("compile_s", "{:.1f}"), ("run_s", "{:.1f}"),
    ("particle_steps_per_s", "{:.3g}"), ("interactions_per_s", "{:.3g}"),
    ("fraction_of_gather_limit", "{:.2f}"), ("steps_per_build", "{:.1f}"), ("reruns", "{}"),
    ("dt_over_limit", "{:.2f}"),
    ("peak_rss_mb", "{:.0f}"), ("peak_device_mb", "{:.0f}"),
    ("front_rms_dz", "{:.3f}"), ("front_rms_dz_shifted", "{:.3f}"), ("grad_over_forward", "{:.2f}"),
    ("forward_mode_over_forward", "{:.2f}"),
]  # fmt: skip


def markdown(rows: list[dict], mach: dict, command: str) -> str:
    # A column no row fills (peak_device_mb on the CPU backend) is left out.
    cols = [(c, f) for c, f in COLUMNS if c != "peak_device_mb"
            or any(r.get(c) is not None for r in rows)]  # fmt: skip
    head = "| " + " | ".join(c for c, _ in cols) + " |"
    sep = "|" + "---|" * len(cols)
    lines = [
        f"Machine: {describe(mach)}.",
        f"Command: `{command}`. Front error: RMS of Z - Z_exp against Koshizuka & Oka "
        f"(L = 0.146 m), raw and after the best constant time shift.",
        "",
        head,
        sep,
    ]
    for r in rows:
        if "error" in r or "skipped" in r:
            continue
        cells = []
        for c, fmt in cols:
            v = r.get(c)
            cells.append("-" if v is None else fmt.format(v))
        lines.append("| " + " | ".join(cells) + " |")
    failed = [r for r in rows if "error" in r]
    if failed:
        lines.append("")
    for r in failed:
        lines.append(f"Failed row: {_label(r)}: {r['error']}")
    skipped = [_label(r) for r in rows if "skipped" in r]
    if skipped:
        lines += ["", f"Not run ({rows[-1]['skipped']}): " + "; ".join(skipped) + "."]
    return "\n".join(lines) + "\n"


def _label(spec: dict) -> str:
    return f"{spec['dim']}D nx {spec['nx']} {spec['model']} {spec['precision']}"


def plot(rows: list[dict], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 5))
    marks = {"sph": "o", "xsph": "s", "les": "^"}
    for r in rows:
        if r.get("front_rms_dz") is None:
            continue
        color = "C0" if r["precision"] == "float32" else "C1"
        ax.scatter(r["run_s"], r["front_rms_dz"], marker=marks[r["model"]], color=color)
        ax.annotate(f"{r['dim']}D nx{r['nx']}", (r["run_s"], r["front_rms_dz"]), fontsize=7)
    for m, k in marks.items():
        ax.scatter([], [], marker=k, color="gray", label=m)
    ax.scatter([], [], color="C0", label="float32")
    ax.scatter([], [], color="C1", label="float64")
    ax.set_xscale("log")
    ax.set_xlabel(f"wall time to t = {T_END} s (s)")
    ax.set_ylabel("front RMS error in Z = x/L")
    ax.set_title("speed against error (Koshizuka & Oka front)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)  # the plot is redrawn after every row


#: Simulated time of the ensemble speed rows (s): long enough that the neighbour
#: rebuilds and the front's growth are the dam break's, short enough to repeat.
ENSEMBLE_T_END = 0.1


def ensemble_row(*, nx: int, members: int, precision: str, t_end: float = ENSEMBLE_T_END,
                 repeats: int = 3) -> dict:  # fmt: skip
    """One run (jaxsph.integrate.rollout, jitted, of the first member) against an
    ensemble of ``members`` (jaxsph.ensemble.run_ensemble: the lattice jittered by
    0.05 dx, one vmapped call), 2D dam break, `les` with the paper's step and
    continuity, to ``t_end``: both compiled
    first, then timed alternately ``repeats`` times in this process (the machine's
    speed drifts between runs), the fastest of each kept. Reports member-particle-steps
    per second of each and their ratio (ensemble / single; 1 means no gain from
    batching)."""
    import jax

    from jaxsph.scenes.base import enable_precision

    enable_precision(precision)
    from jaxsph.ensemble import replicate, run_ensemble
    from jaxsph.integrate import rollout
    from jaxsph.observables import Observer
    from jaxsph.scenes import dam_break
    from jaxsph.state import PAPER_SCHEME

    sc = dam_break(nx=nx, model="les", precision=precision, physics_overrides=PAPER_SCHEME)
    c = sc.config
    n_blocks = int(math.ceil(t_end / (c.dt * c.rebuild_every)))
    steps = n_blocks * c.rebuild_every
    obs = Observer()
    states = replicate(sc, members=members, jitter=0.05, seed=0)
    single = jax.jit(lambda s: rollout(c, sc.params, s, sc.walls, n_blocks=n_blocks,
                                       observe=obs)[1:])  # fmt: skip
    first = jax.tree.map(lambda a: a[0], states)

    def once(m):
        t = time.perf_counter()
        if m == 1:
            flags = jax.block_until_ready(single(first))[1]
        else:
            flags = run_ensemble(sc, states, n_blocks=n_blocks, observe=obs).flags
        _no_overflow(flags, f"{m}-member")
        return time.perf_counter() - t

    compile_s, best = _alternate({m: functools.partial(once, m) for m in (1, members)},
                                 repeats)  # fmt: skip
    rate = {m: m * c.n_fluid * steps / best[m] for m in best}
    return {"kind": "ensemble", "dim": 2, "nx": nx, "model": "les", "precision": precision,
            "members": members, "t_end": n_blocks * c.rebuild_every * c.dt, "steps": steps,
            "n_fluid": c.n_fluid, "single_s": best[1], "ensemble_s": best[members],
            "first_call_s": compile_s, "single_member_particle_steps_per_s": rate[1],
            "ensemble_member_particle_steps_per_s": rate[members],
            "ratio": rate[members] / rate[1], "repeats": repeats,
            "devices": len(jax.devices())}  # fmt: skip


def _no_overflow(flags, what: str) -> None:
    """RuntimeError where the overflow ``flags`` (any shape) of the ``what`` run are set:
    a timed run that re-ran no chunk is the only one worth timing."""
    import numpy as np

    if int(np.bitwise_or.reduce(np.atleast_1d(np.asarray(flags)))):
        raise RuntimeError(f"the {what} run overflowed its neighbour lists")


def _alternate(runs: dict, repeats: int) -> tuple[dict, dict]:
    """({label: first call's s}, {label: fastest of ``repeats`` calls' s}) of each of
    ``runs`` (label -> a callable returning its seconds): all called once (the compile),
    then in turn, so that the machine's drift reaches every label alike."""
    first = {k: f() for k, f in runs.items()}
    best = dict.fromkeys(runs, math.inf)
    for _ in range(repeats):
        for k, f in runs.items():
            best[k] = min(best[k], f())
    return first, best


def _versus(nx: int, scenes: dict, *, t_end: float, repeats: int) -> dict:
    """Two or more builds of one 2D dam break (label -> scene) to ``t_end``: each
    compiled first, then timed alternately ``repeats`` times in this process, the
    fastest of each kept. Returns the row's common fields and, per label, its seconds
    and particle-steps per second."""
    import jax

    from jaxsph.integrate import rollout
    from jaxsph.observables import Observer

    obs = Observer()
    runs, steps = {}, {}
    for label, sc in scenes.items():
        c = sc.config
        n_blocks = int(math.ceil(t_end / (c.dt * c.rebuild_every)))
        steps[label] = n_blocks * c.rebuild_every
        fn = jax.jit(functools.partial(rollout, c, sc.params, n_blocks=n_blocks, observe=obs))

        def once(fn=fn, sc=sc, label=label):
            t = time.perf_counter()
            flags = jax.block_until_ready(fn(sc.state, sc.walls))[2]
            _no_overflow(flags, label)
            return time.perf_counter() - t

        runs[label] = once
    first, best = _alternate(runs, repeats)
    label = next(iter(scenes))
    row = {"dim": 2, "nx": nx, "model": "les", "t_end": steps[label] * c.dt,
           "steps": steps[label], "n_fluid": c.n_fluid, "first_call_s": first,
           "repeats": repeats, "devices": len(jax.devices())}  # fmt: skip
    for k in scenes:
        row[f"{k}_s"] = best[k]
        row[f"{k}_particle_steps_per_s"] = c.n_fluid * steps[k] / best[k]
    return row


def mixed_row(*, nx: int, t_end: float = ENSEMBLE_T_END, repeats: int = 3) -> dict:
    """The 2D dam break (`les`, the paper's step and continuity) to ``t_end`` in
    precision float32 against 'mixed' (float32 arithmetic over float64 positions and
    densities), timed alternately in this process (_versus). Reports particle-steps per
    second of each and their ratio (mixed / float32)."""
    from jaxsph.scenes import dam_break
    from jaxsph.scenes.base import enable_precision
    from jaxsph.state import PAPER_SCHEME

    enable_precision("mixed")
    scenes = {p: dam_break(nx=nx, model="les", precision=p, physics_overrides=PAPER_SCHEME)
              for p in ("float32", "mixed")}  # fmt: skip
    row = _versus(nx, scenes, t_end=t_end, repeats=repeats)
    ratio = row["mixed_particle_steps_per_s"] / row["float32_particle_steps_per_s"]
    return {"kind": "mixed", **row, "ratio": ratio}


def integrator_row(*, nx: int, t_end: float = ENSEMBLE_T_END, repeats: int = 3) -> dict:
    """The 2D dam break (`les`, float32) to ``t_end`` with the paper's predictor-corrector
    against integrator 'verlet' (Physics.integrator), both with the paper's continuity
    equation, timed alternately in this process (_versus). Reports particle-steps per
    second of each and their ratio (verlet / pc)."""
    from jaxsph.scenes import dam_break
    from jaxsph.state import PAPER_SCHEME

    scenes = {k: dam_break(nx=nx, model="les", physics_overrides=dict(PAPER_SCHEME, integrator=k))
              for k in ("pc", "verlet")}  # fmt: skip
    row = _versus(nx, scenes, t_end=t_end, repeats=repeats)
    ratio = row["verlet_particle_steps_per_s"] / row["pc_particle_steps_per_s"]
    return {"kind": "integrator", **row, "ratio": ratio}


def versus_main(a) -> int:
    """``jaxsph bench --mixed`` or ``--integrators``: mixed_row or integrator_row for
    each --nx (default 20), printed and written (--json) after every row."""
    build, (x, y), flag = ((mixed_row, ("float32", "mixed"), "--mixed") if a.mixed
                           else (integrator_row, ("pc", "verlet"), "--integrators"))  # fmt: skip
    mach = machine()
    rows = []
    for n in [int(v) for v in (a.nx or "20").split(",")]:
        print(f"2D nx {n} les: {x} against {y}, alternating", flush=True)
        row = build(nx=n)
        rows.append(row)
        print(f"    {x} {row[f'{x}_s']:.2f} s, {y} {row[f'{y}_s']:.2f} s: "
              f"{row[f'{x}_particle_steps_per_s'] / 1e6:.3f} against "
              f"{row[f'{y}_particle_steps_per_s'] / 1e6:.3f} M particle-steps/s, ratio "
              f"{row['ratio']:.2f}", flush=True)  # fmt: skip
        if a.json:
            from jaxsph.io import write_json

            write_json(a.json, {"machine": mach, "command": f"jaxsph bench {flag}", "rows": rows})
    return 0


def ensemble_main(a) -> int:
    """``jaxsph bench --members M``: ensemble_row for each --nx (default 20) and
    --precisions (default float32), printed and written (--json) after every row."""
    nx = [int(v) for v in (a.nx or "20").split(",")]
    precs = _subset("precisions", a.precisions, FULL["precisions"]) or ("float32",)
    mach = machine()
    rows = []
    cores = os.cpu_count() or 1
    for n in nx:
        for p in precs:
            for devices in sorted({1, cores}):
                print(f"2D nx {n} les {p}: 1 run against {a.members} members, alternating, "
                      f"{devices} CPU device(s)", flush=True)  # fmt: skip
                row = _ensemble_subprocess(n, a.members, p, devices)
                rows.append(row)
                if "error" in row:
                    print(f"    failed: {row['error']}", flush=True)
                else:
                    print(f"    single {row['single_s']:.2f} s, ensemble {row['ensemble_s']:.2f} "
                          f"s: {row['single_member_particle_steps_per_s'] / 1e6:.3f} against "
                          f"{row['ensemble_member_particle_steps_per_s'] / 1e6:.3f} M "
                          f"member-particle-steps/s, ratio {row['ratio']:.2f}",
                          flush=True)  # fmt: skip
                if a.json:
                    from jaxsph.io import write_json

                    command = f"jaxsph bench --members {a.members}"
                    write_json(a.json, {"machine": mach, "command": command, "rows": rows})
    return 0


def _ensemble_subprocess(nx: int, members: int, precision: str, devices: int) -> dict:
    """ensemble_row in its own process, whose CPU platform has ``devices`` devices
    (XLA_FLAGS; the members split over them where they divide)."""
    env = dict(os.environ)
    flags = " ".join(f for f in env.get("XLA_FLAGS", "").split()
                     if "xla_force_host_platform_device_count" not in f)  # fmt: skip
    if devices > 1:
        flags += f" --xla_force_host_platform_device_count={devices}"
    env["XLA_FLAGS"] = flags.strip()
    proc = subprocess.run(
        [sys.executable, "-m", "jaxsph.cli", "bench", "--row",
         json.dumps({"kind": "ensemble", "nx": nx, "members": members,
                     "precision": precision})],
        capture_output=True, text=True, env=env,
    )  # fmt: skip
    if proc.returncode != 0:
        err = (proc.stderr.strip().splitlines() or ["failed"])[-1]
        return {"nx": nx, "precision": precision, "members": members, "error": err}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(a) -> int:
    """Run the matrix, one subprocess per row, writing the outputs after every row."""
    if a.row:
        spec = json.loads(a.row)
        if spec.get("kind") == "ensemble":
            spec.pop("kind")
            print(json.dumps(ensemble_row(**spec)))
        else:
            print(json.dumps(run_row(spec)))
        return 0
    chosen = [f for f, on in (("--members", a.members), ("--mixed", a.mixed),
                              ("--integrators", a.integrators)) if on]  # fmt: skip
    if len(chosen) > 1:
        raise ValueError(f"{' and '.join(chosen)} are different benchmarks: give one")
    physics = {k: v for k, v in (("integrator", a.integrator),
                                 ("continuity", a.continuity)) if v is not None}  # fmt: skip
    if chosen and physics:
        given = " and ".join(f"--{k}" for k in physics)
        raise ValueError(f"{given} set the matrix's rows, not {chosen[0]}'s")
    if a.members:
        return ensemble_main(a)
    if a.mixed or a.integrators:
        return versus_main(a)
    nx = _subset("nx", a.nx, (QUICK if a.quick else FULL)["2d_nx"])
    precisions = _subset("precisions", a.precisions, FULL["precisions"])
    models = _subset("models", a.models, FULL["models"])
    if physics.get("continuity") == "xsph" and "sph" in (models or FULL["models"]):
        raise ValueError("--continuity xsph uses the XSPH velocity: give --models xsph,les")
    specs = matrix(a.quick, nx=nx and tuple(int(v) for v in nx), precisions=precisions,
                   models=models, physics=physics)  # fmt: skip
    mach = machine()
    command = " ".join(
        ["jaxsph bench"]
        + (["--quick"] if a.quick else [])
        + ([f"--nx {a.nx}"] if a.nx else [])
        + ([f"--precisions {a.precisions}"] if a.precisions else [])
        + ([f"--models {a.models}"] if a.models else [])
        + [f"--{k} {v}" for k, v in physics.items()]
        + ([f"--deadline {a.deadline:g}"] if a.deadline is not None else [])
    )
    rows: list[dict] = []
    start = time.monotonic()
    for i, spec in enumerate(specs):
        label = _label(spec)
        if a.deadline is not None and time.monotonic() - start >= a.deadline:
            # Rows not started by the deadline are listed, not silently dropped.
            why = f"the {a.deadline:g} s deadline had passed"
            rows += [{**s, "skipped": why} for s in specs[i:]]
            print(f"[{i + 1}/{len(specs)}] deadline: {len(specs) - i} rows not run", flush=True)
            write(a, rows, mach, command)
            break
        print(f"[{i + 1}/{len(specs)}] {label}", flush=True)
        proc = subprocess.run(
            [sys.executable, "-m", "jaxsph.cli", "bench", "--row", json.dumps(spec)],
            capture_output=True, text=True,
        )  # fmt: skip
        if proc.returncode != 0:
            err = (proc.stderr.strip().splitlines() or ["failed"])[-1]
            print(f"    failed: {err}", flush=True)
            rows.append({**spec, "error": err})
            write(a, rows, mach, command)
            continue
        row = json.loads(proc.stdout.strip().splitlines()[-1])
        rows.append(row)
        err = (
            "front RMS {:.3f} ({:.3f} shifted)".format(
                row["front_rms_dz"], row["front_rms_dz_shifted"]
            )
            if row["front_rms_dz"] is not None
            else "speed only"
        )
        print(f"    {row['particle_steps_per_s'] / 1e6:.3f} M particle-steps/s, {err}",
              flush=True)  # fmt: skip
        write(a, rows, mach, command)
    return 0


def _subset(name: str, given: str | None, allowed) -> tuple[str, ...] | None:
    """A comma list narrowing the matrix, each item one the matrix has (ValueError)."""
    if given is None:
        return None
    items = tuple(v.strip() for v in given.split(","))
    allowed = tuple(str(v) for v in allowed)
    bad = [v for v in items if v not in allowed]
    if bad:
        raise ValueError(f"--{name} takes a comma list from {','.join(allowed)}, "
                         f"not {','.join(bad)!r}")  # fmt: skip
    return items


def write(a, rows: list[dict], mach: dict, command: str) -> None:
    """(Re)write the JSON, Markdown and plot outputs from the rows so far."""
    good = [r for r in rows if "error" not in r and "skipped" not in r]
    if a.json:
        from jaxsph.io import write_json

        write_json(a.json, {"machine": mach, "command": command, "rows": rows})
    if a.markdown:
        with open(a.markdown, "w") as fh:
            fh.write(markdown(rows, mach, command))
    if a.plot and good:
        plot(good, a.plot)
