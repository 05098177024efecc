"""``jaxsph gauges FILE.h5``: a run's gauge series as a table, a CSV file and a figure."""

from __future__ import annotations

import numpy as np

from jaxsph.gauges import UNITS
from jaxsph.io import read


def summary(run) -> str:
    """One line per gauge: kind, position (a front: the direction it runs along), the
    first and last values, the extremes and when the largest was reached."""
    if not run.gauges:
        raise ValueError(f"{run.path} has no gauges")
    if not len(run.t):
        raise ValueError(f"{run.path} has no complete frame yet")
    lines = [f"{len(run.gauges)} gauges, t from {run.t[0]:.4g} to {run.t[-1]:.4g} s",
             f"{'gauge':8s} {'kind':9s} {'position or direction':24s} {'first':>11s} "
             f"{'last':>11s} {'min':>11s} {'max':>11s} {'t at max (s)':>12s}"]  # fmt: skip
    for name, g in run.gauges.items():
        v = np.asarray(g.value, float)
        pos = ", ".join(f"{x:.4g}" for x in g.position)
        ok = np.isfinite(v)
        if ok.any():
            lo, hi = np.min(v[ok]), np.max(v[ok])
            t_hi = f"{g.t[ok][np.argmax(v[ok])]:12.4g}"
        else:  # a gauge with no value (NaN throughout)
            lo = hi = float("nan")
            t_hi = f"{'-':>12s}"
        lines.append(f"{name:8s} {g.kind:9s} {pos:24s} {v[0]:11.5g} {v[-1]:11.5g} "
                     f"{lo:11.5g} {hi:11.5g} {t_hi}")  # fmt: skip
    return "\n".join(lines)


def write_csv(run, path: str) -> None:
    """Every gauge as a column beside the time (s); each column's unit in the header.
    The gauges share the front's times in a run file."""
    names = list(run.gauges)
    t = run.gauges[names[0]].t
    cols = [t] + [run.gauges[n].value for n in names]
    head = ",".join(["t_s"] + [f"{n}_{UNITS.get(run.gauges[n].kind, '')}" for n in names])
    np.savetxt(path, np.column_stack(cols), delimiter=",", header=head, comments="", fmt="%.7g")


def plot(run, path: str) -> None:
    """One panel per gauge kind, one line per gauge, against t (s)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kinds = sorted({g.kind for g in run.gauges.values()})
    fig, axes = plt.subplots(len(kinds), 1, figsize=(8, 2.8 * len(kinds)), sharex=True,
                             squeeze=False)  # fmt: skip
    for ax, kind in zip(axes[:, 0], kinds, strict=True):
        for name, g in run.gauges.items():
            if g.kind == kind:
                ax.plot(g.t, g.value, lw=1, label=name)
        ax.set_ylabel(f"{kind} ({UNITS.get(kind, '')})")
        ax.legend(fontsize=7, ncol=4)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("t (s)")
    a = run.attrs
    title = f"{a.get('scene', '')}: {a.get('model', '')}, dx {a.get('dx', 0):.4g} m"
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(a) -> int:
    run = read(a.file)
    print(summary(run))
    if a.csv:
        write_csv(run, a.csv)
        print(f"wrote {a.csv}")
    if a.plot:
        plot(run, a.plot)
        print(f"wrote {a.plot}")
    return 0
