"""What a fitted C_S amounts to: the eddy viscosity it makes over a run, the
Smagorinsky length C_S Delta, and the front of a constant viscosity beside it.

``calibrate eddy --nx N --cs C_S [--nu LIST]`` runs the dam break of a fit (the `les`
model at C_S, to the end of the data window) and reports, at each saved frame, the
fluid's eddy viscosity nu_t = (C_S Delta)^2 |S| (eq. 26; mean, median, 90th percentile
and largest, in m^2/s), their time means over the run, and the front's RMS against
the data. Each value of ``--nu`` then runs the `xsph` model (the same equations
without nu_t) with that constant molecular viscosity, and reports its front against
the data and against the `les` front.

A subgrid viscosity shrinks as the spacing h does. If the fitted nu_t does not, the
data fix a physical viscosity, and with it the length C_S Delta, not C_S
(docs/calibration.md, "What a fitted C_S stands for").
"""

from __future__ import annotations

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

    rows = []
    for fr in result.frames:
        dtype = sc.state.position.dtype
        s = State(*(jnp.asarray(fr[k], dtype) for k in ("position", "velocity", "density")))
        rows.append(field_statistics(field(s, sc.walls)))
    out = {k: np.array([r[k] for r in rows]) for k in STATISTICS}
    return dict(t=np.array([fr["t"] for fr in result.frames]), **out)


def time_means(history: dict[str, np.ndarray]) -> dict[str, float]:
    """Each of STATISTICS averaged over the frames after the start (the water starts at
    rest, where nu_t is 0), m^2/s."""
    after = history["t"] > 0.0
    return {k: float(np.mean(history[k][after])) for k in STATISTICS}


def smagorinsky_length(scene) -> float:
    """C_S Delta = C_S delta_h h (m): the mixing length of eq. 26."""
    p = scene.params
    return float(p.cs) * float(p.delta_h) * float(scene.config.h)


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
