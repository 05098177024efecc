"""Experimental surge-front datasets, shipped as package data.

Each dataset is a CSV of (T, Z) with T = t sqrt(2 g / L) and Z = x / L, where L is the
column width (``length_scale_m`` in the header) and x is measured from the wall behind
the column. The header comments cite the original publication and name where the
digitised values came from.
"""

from __future__ import annotations

import dataclasses
import math
import os

import numpy as np

G = 9.81
DEFAULT = "koshizuka-oka-1996"
NAMES = ("koshizuka-oka-1996", "martin-moyce-1952-n2")
#: The front is compared only while it is clear of the far wall (at Z = 4).
Z_WINDOW = 3.8


@dataclasses.dataclass(frozen=True)
class Dataset:
    """Front data: T, Z (dimensionless arrays) for a column of width L (m)."""

    name: str
    T: np.ndarray
    Z: np.ndarray
    L: float
    source: str

    @property
    def t(self) -> np.ndarray:
        """Times in s."""
        return self.T / math.sqrt(2.0 * G / self.L)

    def window(self, z_max: float = Z_WINDOW, t_min: float = 0.0,
               t_max: float = math.inf) -> Dataset:  # fmt: skip
        """Points with Z <= z_max (front clear of the far wall) and t_min <= t <= t_max."""
        keep = (self.Z <= z_max) & (self.t >= t_min) & (self.t <= t_max)
        return dataclasses.replace(self, T=self.T[keep], Z=self.Z[keep])


def _parse(text: str, name: str, length: float | None) -> Dataset:
    rows, comments = [], []
    for line in text.splitlines():
        line = line.strip()
        if not line:
            continue
        if line.startswith("#"):
            comments.append(line[1:].strip())
            if "length_scale_m" in line and length is None:
                length = float(line.split("=")[1])
            continue
        parts = line.replace(";", ",").split(",")
        try:
            rows.append([float(parts[0]), float(parts[1])])
        except (ValueError, IndexError):
            if rows:
                raise ValueError(f"{name}: cannot read the line {line!r} as T,Z") from None
    if not rows:
        raise ValueError(f"{name}: no (T, Z) rows found")
    if length is None:
        raise ValueError(f"{name}: no length scale; give --length L (column width in m)")
    if not length > 0:
        raise ValueError(f"{name}: the length scale must be positive, not {length}")
    a = np.asarray(rows, float)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains non-finite values")
    if np.any(np.diff(a[:, 0]) <= 0):
        raise ValueError(f"{name}: T must increase strictly")
    return Dataset(name=name, T=a[:, 0], Z=a[:, 1], L=float(length), source="\n".join(comments))


def load(name_or_path: str = DEFAULT, length: float | None = None) -> Dataset:
    """A shipped dataset by name, or a CSV file of T,Z (with ``length`` in m)."""
    if name_or_path in NAMES:
        path = os.path.join(os.path.dirname(__file__), "datasets", f"{name_or_path}.csv")
        with open(path) as fh:
            return _parse(fh.read(), name_or_path, length)
    if not os.path.isfile(name_or_path):
        raise ValueError(
            f"unknown dataset {name_or_path!r}: not one of {', '.join(NAMES)} and not a file"
        )
    with open(name_or_path) as fh:
        return _parse(fh.read(), os.path.basename(name_or_path), length)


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


def best_shift_rms(t, x, data: Dataset, max_shift: float = 0.1) -> tuple[float, float]:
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
