"""Experimental water-column collapse data, shipped as package data.

A dataset is one experiment: a surge-front series and, where measured, a residual
column height series and the series of any gauges (jaxsph.gauges) of the scene that
models it, all sharing one time origin (so one gate delay t0).

* front (``<name>.csv``): T = t sqrt(2 g / L), Z = x / L, where L is the column width
  (``length_scale_m`` in the header) and x is measured from the wall behind the column;
* height (``<name>-height.csv``, optional): tau = t sqrt(g / L), H = h / (n^2 L), h the
  column height at that wall and n^2 its initial height over width
  (``height_ratio_n2``).

Each file states its measurement error in its header, with the reason, as two
standard deviations in the units of its columns: ``time_error_sd`` and
``value_error_sd``. The standard error of point i is

    sd_i^2 = value_error_sd^2 + (dy/dt_i * time_error_sd)^2,

the time error converted to the value by the local slope of the data (central
differences, numpy.gradient); the likelihood (calibrate.likelihood) adds the model's
ensemble variance to sd_i^2.

* gauge (``load_gauge``, ``Dataset.with_gauges``): a CSV of t (s), value (the gauge's
  unit: Pa for a pressure probe, m for a height probe or a front), whose header states
  ``time_error_sd`` (s) and ``value_error_sd`` (that unit) in the same way. It is
  compared with the scene's gauge of the same name (``calibrate fit --case FILE.toml
  --gauge-data NAME=FILE.csv``).

Koshizuka & Oka: half a video frame (1/60 s) as one
standard deviation in time. Martin & Moyce: the tabulation step s of each column as a
uniform rounding error, sd = s / sqrt(12) (0.01 in T, Z and tau; 1/18 in H). The
header comments cite the original publication and name where the digitised values
came from.
"""

from __future__ import annotations

import dataclasses
import math
import os

import numpy as np

__all__ = [
    "DEFAULT",
    "G",
    "GAUGE_DATA",
    "NAMES",
    "SERIES",
    "Z_WINDOW",
    "Dataset",
    "Series",
    "best_shift_rms",
    "front_rms",
    "load",
    "load_gauge",
    "shipped_gauges",
]

G = 9.81
DEFAULT = "koshizuka-oka-1996"
NAMES = ("koshizuka-oka-1996", "martin-moyce-1952-n2")
#: The kinds of series a dataset can hold besides its gauges' (named by the gauge).
SERIES = ("front", "height")
#: The kind of a gauge's series.
GAUGE_DATA = "gauge"
#: The front is compared only while it is clear of the far wall (at Z = 4).
Z_WINDOW = 3.8
_DIR = os.path.join(os.path.dirname(__file__), "datasets")


@dataclasses.dataclass(frozen=True)
class Series:
    """One measured series y(t) of an experiment, with a standard error per point.

    kind: "front" (y = Z = x / L), "height" (y = H = h / (n^2 L)) or "gauge" (y in the
    gauge's own unit). t: times (P,) in s. y: values (P,). sd: standard errors of y
    (P,) (module docstring), or None where the file states no error. scale: the
    simulated quantity's unit (m, or the gauge's) per unit y: L for the front, n^2 L
    for the height, 1 for a gauge. name: the observable's name, the gauge's for a gauge
    series.
    """

    kind: str
    t: np.ndarray
    y: np.ndarray
    sd: np.ndarray | None
    scale: float
    name: str = ""

    @property
    def label(self) -> str:
        return self.name or self.kind

    def select(self, keep) -> Series:
        sd = None if self.sd is None else self.sd[keep]
        return dataclasses.replace(self, t=self.t[keep], y=self.y[keep], sd=sd)


@dataclasses.dataclass(frozen=True)
class Dataset:
    """Front data T, Z (dimensionless arrays) for a column of width L (m), with the
    front's standard errors Z_sd (None if unstated), an optional height Series and the
    gauge Series (``with_gauges``)."""

    name: str
    T: np.ndarray
    Z: np.ndarray
    L: float
    source: str
    Z_sd: np.ndarray | None = None
    height: Series | None = None
    gauges: tuple[Series, ...] = ()

    @property
    def t(self) -> np.ndarray:
        """Times in s."""
        return self.T / math.sqrt(2.0 * G / self.L)

    @property
    def front(self) -> Series:
        return Series(kind="front", t=self.t, y=self.Z, sd=self.Z_sd, scale=self.L)

    def with_gauges(self, *series: Series) -> Dataset:
        """The dataset with these gauge series added (ValueError for a name it holds)."""
        names = [g.name for g in self.gauges]
        for g in series:
            if g.kind != GAUGE_DATA or not g.name:
                raise ValueError(f"not a named gauge series: {g.kind} {g.name!r}")
            if g.name in names or g.name in SERIES:
                raise ValueError(f"dataset {self.name} already has a series {g.name!r}")
            names.append(g.name)
        return dataclasses.replace(self, gauges=self.gauges + tuple(series))

    def series(self, kinds=("front",)) -> tuple[Series, ...]:
        """The series of the given kinds or gauge names, in that order; ValueError for
        one it lacks."""
        gauges = {g.name: g for g in self.gauges}
        out = []
        for k in kinds:
            if k not in SERIES and k not in gauges:
                known = ", ".join(SERIES + tuple(gauges))
                raise ValueError(f"unknown observable {k!r}; choose from {known}")
            s = gauges.get(k) or (self.front if k == "front" else self.height)
            if s is None:
                raise ValueError(f"dataset {self.name} has no {k} series")
            out.append(s)
        return tuple(out)

    def window(self, *, z_max: float = Z_WINDOW, t_min: float = 0.0,
               t_max: float = math.inf) -> Dataset:  # fmt: skip
        """Front points with Z <= z_max (front clear of the far wall) and
        t_min <= t <= t_max; height points from t_min to the last front point kept
        (after it the modelled front has reached the far wall), and so are gauge
        points."""
        keep = (self.Z <= z_max) & (self.t >= t_min) & (self.t <= t_max)
        out = dataclasses.replace(self, T=self.T[keep], Z=self.Z[keep],
                                  Z_sd=None if self.Z_sd is None else self.Z_sd[keep])  # fmt: skip
        t_last = float(self.t[keep][-1]) if keep.any() else -math.inf

        def cut(s):
            return s.select((s.t >= t_min) & (s.t <= t_last))

        h = None if self.height is None else cut(self.height)
        return dataclasses.replace(out, height=h, gauges=tuple(cut(g) for g in self.gauges))


def _standard_errors(t, y, header: dict) -> np.ndarray | None:
    """sd_i = sqrt(value_sd^2 + (dy/dt_i time_sd)^2); t and the error in one time unit."""
    if "time_error_sd" not in header and "value_error_sd" not in header:
        return None
    st, sv = header.get("time_error_sd", 0.0), header.get("value_error_sd", 0.0)
    if st < 0 or sv < 0 or (st == 0 and sv == 0):
        raise ValueError("measurement errors must be >= 0 and not both 0")
    slope = np.gradient(y, t) if len(t) > 1 else np.zeros_like(y)
    return np.sqrt(sv**2 + (slope * st) ** 2)


def _read_csv(text: str, name: str):
    """(rows (P, 2) array, comment lines, header key = value floats) of a two-column CSV."""
    rows, comments, header = [], [], {}
    for line in text.splitlines():
        line = line.strip()
        if not line:
            continue
        if line.startswith("#"):
            comments.append(line[1:].strip())
            key, eq, val = line[1:].partition("=")
            if eq and key.strip().replace("_", "").isalnum():
                try:
                    header[key.strip()] = float(val)
                except ValueError:
                    pass
            continue
        parts = line.replace(";", ",").split(",")
        try:
            rows.append([float(parts[0]), float(parts[1])])
        except (ValueError, IndexError):
            if rows:
                raise ValueError(f"{name}: cannot read the line {line!r} as two numbers") from None
    if not rows:
        raise ValueError(f"{name}: no data rows found")
    a = np.asarray(rows, float)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains non-finite values")
    if np.any(np.diff(a[:, 0]) <= 0):
        raise ValueError(f"{name}: time must increase strictly")
    return a, comments, header


def _parse(text: str, name: str, length: float | None, height_text: str | None = None):
    a, comments, header = _read_csv(text, name)
    if length is None:
        length = header.get("length_scale_m")
    if length is None:
        raise ValueError(f"{name}: no length scale; give --length L (column width in m)")
    if not length > 0:
        raise ValueError(f"{name}: the length scale must be positive, not {length}")
    T, Z = a[:, 0], a[:, 1]
    height = None
    if height_text is not None:
        b, hcomments, hh = _read_csv(height_text, f"{name} (height)")
        n2 = hh.get("height_ratio_n2", 2.0)
        tau_scale = math.sqrt(G / length)
        height = Series(
            kind="height",
            t=b[:, 0] / tau_scale,
            y=b[:, 1],
            sd=_standard_errors(b[:, 0], b[:, 1], hh),
            scale=n2 * float(length),
        )
        comments = comments + ["height series:"] + hcomments
    return Dataset(name=name, T=T, Z=Z, L=float(length), source="\n".join(comments),
                   Z_sd=_standard_errors(T, Z, header), height=height)  # fmt: skip


def load(name_or_path: str = DEFAULT, length: float | None = None) -> Dataset:
    """A shipped dataset by name (its front and, where shipped, its height series), or
    a CSV file of T,Z (front only, with ``length`` in m unless its header gives it)."""
    if name_or_path in NAMES:
        with open(os.path.join(_DIR, f"{name_or_path}.csv")) as fh:
            text = fh.read()
        hpath = os.path.join(_DIR, f"{name_or_path}-height.csv")
        htext = None
        if os.path.isfile(hpath):
            with open(hpath) as fh:
                htext = fh.read()
        return _parse(text, name_or_path, length, htext)
    if not os.path.isfile(name_or_path):
        raise ValueError(
            f"unknown dataset {name_or_path!r}: not one of {', '.join(NAMES)} and not a file"
        )
    with open(name_or_path) as fh:
        return _parse(fh.read(), os.path.basename(name_or_path), length)


def shipped_gauges() -> dict[str, str]:
    """The gauge series shipped with jaxsph: {file name: path}, sorted by name."""
    folder = os.path.join(_DIR, "gauges")
    names = sorted(n for n in os.listdir(folder) if n.endswith(".csv"))
    return {n: os.path.join(folder, n) for n in names}


def load_gauge(path: str, name: str) -> Series:
    """The measured series of the gauge ``name`` from a CSV of t (s), value (the
    gauge's unit) whose header states its errors (module docstring); ValueError names
    the problem (a missing file, no rows, no stated error). ``path`` may also be the
    file name of a shipped gauge series (``shipped_gauges``)."""
    if not os.path.isfile(path):
        shipped = shipped_gauges()
        if path not in shipped:
            raise ValueError(f"{path}: no such file (the shipped gauge series are "
                             f"{', '.join(shipped)})")  # fmt: skip
        path = shipped[path]
    with open(path) as fh:
        a, _, header = _read_csv(fh.read(), os.path.basename(path))
    sd = _standard_errors(a[:, 0], a[:, 1], header)
    if sd is None:
        raise ValueError(f"{path}: states no measurement error (add '# value_error_sd = ...' "
                         "and/or '# time_error_sd = ...' to its header)")  # fmt: skip
    return Series(kind=GAUGE_DATA, t=a[:, 0], y=a[:, 1], sd=sd, scale=1.0, name=name)


def front_rms(t, x, data: Dataset, *, shift: float = 0.0) -> float:
    """RMS of Z_sim - Z_exp over the data window, with the simulation sampled at
    t_exp - shift (s). t, x: the simulated front history (s, m)."""
    d = data.window()
    ts = d.t - shift
    ok = (ts >= t[0]) & (ts <= t[-1])
    if not ok.any():
        return float("nan")
    z = np.interp(ts[ok], t, x) / d.L
    return float(np.sqrt(np.mean((z - d.Z[ok]) ** 2)))


def best_shift_rms(t, x, data: Dataset, *, max_shift: float = 0.1) -> tuple[float, float]:
    """(shift in s, RMS) minimising front_rms over constant time shifts |shift| <= max_shift.

    Only points the shifted simulation covers are compared; a shift must leave at least
    all but one of the window's points inside the simulated time.
    """
    d = data.window()
    best = (0.0, front_rms(t, x, data))
    for s in np.linspace(-max_shift, max_shift, 401):
        ts = d.t - s
        if np.sum((ts >= t[0]) & (ts <= t[-1])) < len(ts) - 1:
            continue
        r = front_rms(t, x, data, shift=s)
        if r < best[1]:
            best = (float(s), r)
    return best
