"""What a fitted C_S amounts to: the eddy viscosity it makes over a run, the
Smagorinsky length C_S Delta, and the front of a constant viscosity beside it.

``calibrate eddy --nx N --cs C_S [--nu LIST] [--members M]`` runs the dam break of a
fit (the `les` model at C_S, to the end of the data window) and reports, at each saved
frame, the fluid's eddy viscosity nu_t = (C_S Delta)^2 |S| (eq. 26; mean, median, 90th
percentile and largest, in m^2/s), their time means over the run, and the front's RMS
against the data. Each value of ``--nu`` then runs the `xsph` model (the same
equations without nu_t) with that constant molecular viscosity, and reports its front
against the data and against the `les` front. Every figure is a statistic over M
members whose initial lattices differ by a seeded jitter (jaxsph.ensemble.replicate):
the mean and standard deviation across them. A `xsph` member starts from the same
jittered lattice as the `les` member it is compared with.

A subgrid viscosity shrinks as the spacing h does. If the fitted nu_t does not, the
data fix a physical viscosity, and with it the length C_S Delta, not C_S
(docs/calibration.md, "What a fitted C_S stands for").
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

#: The statistics of nu_t over the fluid particles that a report gives at each frame.
STATISTICS = ("mean", "median", "p90", "max")


def field_statistics(nu_t) -> dict[str, float]:
    """STATISTICS of a frame's nu_t (N,) over its fluid particles, m^2/s."""
    nu_t = np.asarray(nu_t, dtype=float)
    return dict(mean=float(nu_t.mean()), median=float(np.median(nu_t)),
                p90=float(np.percentile(nu_t, 90)), max=float(nu_t.max()))  # fmt: skip


def nu_t_history(result) -> dict[str, np.ndarray]:
    """The eddy viscosity of every frame of a RunResult kept with ``keep_frames``: the
    frames' times t (s) and each of STATISTICS (m^2/s), (F,) arrays."""
    import jax
    import jax.numpy as jnp

    from jaxsph.integrate import neighbor_table
    from jaxsph.physics import eddy_viscosity_field
    from jaxsph.state import State

    sc = result.scene
    cfg, params = sc.config, sc.params
    if not cfg.physics.les:
        raise ValueError("the scene has no eddy viscosity: its model is not les")

    @jax.jit
    def field(state, walls):
        return eddy_viscosity_field(cfg, params, state, walls, neighbor_table(cfg, state, walls))

    rows, dtype = [], sc.state.position.dtype
    for fr in result.frames:
        s = State(*(jnp.asarray(fr[k], dtype) for k in ("position", "velocity", "density")))
        rows.append(field_statistics(field(s, sc.walls)))
    out = {k: np.array([r[k] for r in rows]) for k in STATISTICS}
    return dict(t=np.array([fr["t"] for fr in result.frames]), **out)


def time_means(history: dict[str, np.ndarray]) -> dict[str, float]:
    """Each of STATISTICS averaged over the frames after the start (the water starts at
    rest, where nu_t is 0), m^2/s."""
    after = history["t"] > 0.0
    return {k: float(np.mean(history[k][after])) for k in STATISTICS}


def filter_width(scene) -> float:
    """The LES filter width Delta = delta_h h (m) of eq. 26 (the paper's 4h)."""
    return float(scene.params.delta_h) * float(scene.config.h)


def smagorinsky_length(scene) -> float:
    """C_S Delta (m): the mixing length of eq. 26."""
    return float(scene.params.cs) * filter_width(scene)


def front_comparison(result, reference, data) -> dict[str, float]:
    """A run's front against the data (RMS of Z, without a shift and at the best shift
    of experiments.best_shift_rms) and against a reference run's front at its times
    (RMS and largest |dZ| up to the data's last time; None without a reference)."""
    from jaxsph.experiments import best_shift_rms, front_rms

    L = data.L
    shift, best = best_shift_rms(result.front_t, result.front_x, data)
    out = dict(rms=front_rms(result.front_t, result.front_x, data), best_rms=best,
               best_shift_s=shift, z_end=float(result.front_x[-1] / L))  # fmt: skip
    if reference is not None:
        t = np.asarray(reference.front_t)
        keep = t <= float(data.window().t[-1])
        dz = (np.interp(t, result.front_t, result.front_x) - reference.front_x)[keep] / L
        out.update(rms_vs_les=float(np.sqrt(np.mean(dz**2))), max_vs_les=float(np.abs(dz).max()))
    return out


def member_scenes(scene, *, members: int, jitter: float, seed: int) -> list:
    """The scene once per member, each starting from its own jittered lattice
    (jaxsph.ensemble.replicate: the same seed gives the same lattices to every scene)."""
    import jax

    from jaxsph.ensemble import replicate

    states = replicate(scene, members=members, jitter=jitter, seed=seed)
    return [dataclasses.replace(scene, state=jax.tree.map(lambda a, m=m: a[m], states))
            for m in range(members)]  # fmt: skip


def spread(rows: list[dict]) -> dict[str, dict]:
    """For each number of the members' dicts ``rows``: its mean, its standard deviation
    across the members (jaxsph.ensemble.mean_std: ddof 1, 0 for one member) and the
    members' values."""
    from jaxsph.ensemble import mean_std

    out = {}
    for k in rows[0]:
        v = np.asarray([r[k] for r in rows], dtype=float)
        mean, sd = mean_std(v)
        out[k] = dict(mean=float(mean), sd=float(sd), members=v.tolist())
    return out


def _pm(s: dict, fmt: str, scale: float = 1.0) -> str:
    """'mean +- sd' of a spread entry, each scaled and formatted by ``fmt``."""
    return f"{scale * s['mean']:{fmt}} +- {scale * s['sd']:{fmt.lstrip('+')}}"


def report(les, constant: dict, data, *, t_end: float, save_every: float, members: int,
           jitter: float, seed: int, log: Callable[[str], None] = print,
           save: Callable[[dict], None] | None = None) -> dict:  # fmt: skip
    """Run the les scene's members, then each constant-viscosity scene's (``constant``:
    {nu: xsph scene}), to t_end with a frame every save_every s; print the lines of
    ``calibrate eddy`` through ``log`` and hand the result so far to ``save`` after
    each scene. Returns the result (the command's JSON)."""
    from jaxsph.driver import simulate
    from jaxsph.integrate import LIMITS

    def runs(scene, keep):
        scenes = member_scenes(scene, members=members, jitter=jitter, seed=seed)
        return [simulate(sc, t_end=t_end, save_every=save_every, keep_frames=keep) for sc in scenes]

    def limits(results):
        ratios = np.max([r.dt_ratios for r in results], axis=0)
        worst = int(np.argmax(ratios))
        return f"largest dt / limit {ratios[worst]:.2f} ({LIMITS[worst]})"

    refs = runs(les, True)
    hists = [nu_t_history(r) for r in refs]
    mean_hist = {k: np.mean([h[k] for h in hists], axis=0) for k in ("t", *STATISTICS)}
    log(f"{'t (s)':>8s}  " + "  ".join(f"{k + ' nu_t':>11s}" for k in STATISTICS)
        + f"  (m^2/s; the mean of {members} member{'s' if members > 1 else ''})")  # fmt: skip
    for i, t in enumerate(mean_hist["t"]):
        log(f"{t:8.3f}  " + "  ".join(f"{mean_hist[k][i]:11.3e}" for k in STATISTICS))
    means = spread([time_means(h) for h in hists])
    log("time mean: " + ", ".join(f"{k} {_pm(means[k], '.3e')}" for k in STATISTICS))
    front = spread([front_comparison(r, None, data) for r in refs])
    log(f"front against {data.name}: RMS {_pm(front['rms'], '.4f')} in Z "
        f"({_pm(front['best_rms'], '.4f')} at a shift of "
        f"{_pm(front['best_shift_s'], '+.1f', 1e3)} ms), Z {_pm(front['z_end'], '.3f')} at "
        f"{t_end:.3g} s; {limits(refs)}")  # fmt: skip
    # The les front's own scatter, the scale of the comparisons below: each member
    # against the next one.
    scatter = None
    if members > 1:
        pairs = [front_comparison(refs[(m + 1) % members], r, data) for m, r in enumerate(refs)]
        scatter = spread([{k: p[k] for k in ("rms_vs_les", "max_vs_les")} for p in pairs])
        log(f"les members against each other: RMS dZ {_pm(scatter['rms_vs_les'], '.4f')}, "
            f"largest {_pm(scatter['max_vs_les'], '.4f')}")  # fmt: skip
    c = les.config
    out = dict(data=data.name, dim=c.dim, cs=float(les.params.cs), dt=c.dt, t_end=t_end,
               h_m=c.h, delta_m=filter_width(les),
               smagorinsky_length_m=smagorinsky_length(les), members=members,
               jitter=jitter, seed=seed,
               history={k: v.tolist() for k, v in mean_hist.items()}, time_mean=means,
               front=front, les_scatter=scatter,
               constant=[])  # fmt: skip
    if save is not None:
        save(out)
    for nu, sc in constant.items():
        res = runs(sc, False)
        cmp = spread([front_comparison(r, ref, data) for r, ref in zip(res, refs, strict=True)])
        log(f"xsph at nu {nu:g} m^2/s: front RMS {_pm(cmp['rms'], '.4f')} "
            f"({_pm(cmp['best_rms'], '.4f')} at {_pm(cmp['best_shift_s'], '+.1f', 1e3)} ms), "
            f"Z {_pm(cmp['z_end'], '.3f')}; against les: RMS dZ "
            f"{_pm(cmp['rms_vs_les'], '.4f')}, largest {_pm(cmp['max_vs_les'], '.4f')}; "
            f"{limits(res)}")  # fmt: skip
        out["constant"].append(dict(nu=nu, dt=sc.config.dt, **cmp))
        if save is not None:
            save(out)
    return out
