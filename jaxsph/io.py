"""Incremental HDF5 output (with an XDMF index for ParaView), resume, and a reader.

Layout (also in docs/output.md):

    /                 attributes: scene, model, dim, dx, h, dt, t_end, g, H0, L, tank size,
                      every Params value, n_fluid, n_wall, n_steps, compile_s, run_s,
                      version, precision, run_args (JSON: the command's options), and
                      for a run from a case file case_toml (its text) and case_file
    /front/t, /front/x          surge-front history (s, m from the inner face of the left wall)
    /gauges/NAME/t, value       each gauge's series at the front's times (s; Pa or m),
                                attributes kind and position (jaxsph.gauges)
    /frames/t                   (F,) s
    /frames/position, velocity  (F, N, d) m, m/s: f4, or f8 for float64 and mixed runs
    /frames/density, pressure   (F, N) kg/m^3, Pa, in the run's precision
    /frames/step                (F,) steps taken at each frame
    /frames/config              (F, 5 + images) the capacities and rebuild interval in
                                force at each frame (columns: its attribute "columns")
    /frames/dt_ratios           (F, 3) largest dt / step limit so far (acoustic, force, viscous)
    /particles/kind             (N,) 0 fluid, 1 wall, 3 obstacle (after the fluid, in
                                that order)

A frame is complete once /frames/t holds its time: its arrays are written and flushed
first, its time last. The fluid rows of a complete frame, with its step and config
row, are everything a restart needs (Writer.resume), so an interrupted run leaves a
valid file with every frame written so far, and ``jaxsph run --resume`` continues it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from typing import NamedTuple

import h5py
import numpy as np

XDMF_FRAME = """    <Grid Name="t{i}" GridType="Uniform">
      <Time Value="{t:.6g}"/>
      <Topology TopologyType="Polyvertex" NumberOfElements="{n}"/>
      <Geometry GeometryType="{geom}">
        <DataItem ItemType="HyperSlab" Dimensions="{n} {d}" Type="HyperSlab">
          <DataItem Dimensions="3 3" Format="XML">{i} 0 0 1 1 1 1 {n} {d}</DataItem>
          <DataItem Dimensions="{f} {n} {d}" Format="HDF">{h5}:/frames/position</DataItem>
        </DataItem>
      </Geometry>
{attrs}    </Grid>
"""
XDMF_ATTR = """      <Attribute Name="{name}" AttributeType="{kind}" Center="Node">
        <DataItem ItemType="HyperSlab" Dimensions="{dims}" Type="HyperSlab">
          <DataItem Dimensions="3 {r}" Format="XML">{start} {stride} {count}</DataItem>
          <DataItem Dimensions="{full}" Format="HDF">{h5}:/frames/{name}</DataItem>
        </DataItem>
      </Attribute>
"""


def check_writable(path: str) -> None:
    """Raise ValueError naming the problem if ``path`` cannot be created."""
    folder = os.path.dirname(os.path.abspath(path)) or "."
    if not path.endswith((".h5", ".hdf5")):
        raise ValueError(f"output file must end in .h5 or .hdf5: {path}")
    if not os.path.isdir(folder):
        raise ValueError(f"output folder does not exist: {folder}")
    if not os.access(folder, os.W_OK):
        raise ValueError(f"output folder is not writable: {folder}")
    if os.path.isdir(path):
        raise ValueError(f"output path is a folder: {path}")


#: The columns of /frames/config: Config fields that a run may grow, then one ghost
#: capacity per mirror image.
CONFIG_COLUMNS = ("cell_cap", "k_cap", "wall_rows", "kw_cap", "rebuild_every")
FRAME_ARRAYS = ("position", "velocity", "density", "pressure")


def _config_row(config) -> np.ndarray:
    return np.asarray([getattr(config, k) for k in CONFIG_COLUMNS] + list(config.ghost_caps))


def scene_attrs(scene) -> dict:
    """The root attributes that describe ``scene``: its metadata (scene, model, H0, L,
    tank size, walls, a case file's path and text, and how the start was settled,
    settled_*: jaxsph.packing.Settled), the Config constants (dim, dx,
    h, dt, g, particle counts, c0, rho0), every Params value (param_*) and Physics
    switch (physics_*), the precision and the package version."""
    import jaxsph

    c, m = scene.config, scene.meta
    attrs = {k: m[k] for k in ("scene", "model", "H0", "L", "tank_length", "tank_height",
                                "tank_width", "walls", "case_file", "case_toml")
             if k in m}  # fmt: skip
    attrs.update({k: getattr(c, k) for k in ("dim", "dx", "h", "dt", "g", "n_fluid", "n_wall",
                                              "n_solid", "c0", "rho0")})  # fmt: skip
    attrs.update(precision=m.get("precision", str(np.dtype(scene.dtype))),
                 version=jaxsph.__version__)  # fmt: skip
    attrs.update({f"settled_{k}": v for k, v in m.get("settled", {}).items()})
    attrs.update({f"param_{k}": v for k, v in scene.params.as_dict().items()})
    attrs.update({f"physics_{k}": v for k, v in vars(c.physics).items()})
    return attrs


#: What a frame must hold to restart a run from it.
_RESTART_DATA = ("t", "step", "config", "dt_ratios", *FRAME_ARRAYS)


def _complete_frames(f) -> int:
    """How many frames of the open run file ``f`` hold everything a restart needs (0
    where one of those datasets is missing)."""
    if any(f"frames/{k}" not in f for k in _RESTART_DATA):
        return 0
    return min(f[f"frames/{k}"].shape[0] for k in _RESTART_DATA)


class SettledStart(NamedTuple):
    """A run file's settled start (settled_start): its settled_* attributes (fields,
    without the prefix), all its attributes, and the fluid's positions and densities in
    its first frame."""

    fields: dict
    attrs: dict
    position: np.ndarray
    density: np.ndarray


def settled_start(path: str) -> SettledStart | None:
    """The settled start that the run file ``path`` records, read in one opening, or
    None where the file cannot be read, records no settled start or holds no complete
    first frame. The first frame of a run is its start (step 0)."""
    try:
        with h5py.File(path, "r") as f:
            a = {k: _plain(v) for k, v in f.attrs.items()}
            fields = {k[len("settled_") :]: v for k, v in a.items() if k.startswith("settled_")}
            if not fields or _complete_frames(f) == 0 or int(f["frames/step"][0]) != 0:
                return None
            fluid = f["particles/kind"][:] == 0
            x, rho = f["frames/position"][0][fluid], f["frames/density"][0][fluid]
            return SettledStart(fields, a, x, rho)
    except (OSError, KeyError):
        return None


class Writer:
    """Appends fronts and frames of a run of ``scene`` to an HDF5 file, flushing after
    each append. Frames are stored in the scene's precision (f4 or f8)."""

    def __init__(self, path: str, *, scene, attrs: dict | None = None):
        from jaxsph import boundary

        c = scene.config
        attrs = scene_attrs(scene) if attrs is None else attrs
        self.path, self.dim = path, c.dim
        self.f = h5py.File(path, "w")
        for k, v in attrs.items():
            self.f.attrs[k] = v
        kinds = boundary.point_kinds(c)
        kinds = np.concatenate([kinds[: c.n_fluid + c.n_wall], kinds[c.solid_start :]])
        self.f.create_dataset("particles/kind", data=kinds.astype(np.int8))
        n, dtype = len(kinds), np.dtype(scene.dtype)
        mk = self.f.create_dataset
        mk("front/t", (0,), maxshape=(None,), dtype="f8", chunks=(1024,))
        mk("front/x", (0,), maxshape=(None,), dtype="f8", chunks=(1024,))
        self.gauge_names = [g.name for g in scene.gauges]
        for g in scene.gauges:
            for k in ("t", "value"):
                mk(f"gauges/{g.name}/{k}", (0,), maxshape=(None,), dtype="f8", chunks=(1024,))
            group = self.f[f"gauges/{g.name}"]
            group.attrs.update(kind=g.kind, position=np.asarray(g.position, float))
            group.attrs.update({k: v for k, v in g.attrs().items() if v is not None})
        mk("frames/t", (0,), maxshape=(None,), dtype="f8", chunks=(64,))
        mk("frames/step", (0,), maxshape=(None,), dtype="i8", chunks=(64,))
        ncol = len(_config_row(c))
        cfg = mk("frames/config", (0, ncol), maxshape=(None, ncol), dtype="i8", chunks=(64, ncol))
        cfg.attrs["columns"] = " ".join(CONFIG_COLUMNS) + " ghost_caps..."
        mk("frames/dt_ratios", (0, 3), maxshape=(None, 3), dtype="f8", chunks=(64, 3))
        for name, shape in zip(FRAME_ARRAYS, ((n, c.dim), (n, c.dim), (n,), (n,)), strict=True):
            mk(f"frames/{name}", (0, *shape), maxshape=(None, *shape), dtype=dtype,
               chunks=(1, *shape))  # fmt: skip
        self.f.flush()

    @classmethod
    def resume(cls, path: str, *, scene):
        """Open the file of an interrupted run of ``scene`` for appending.

        Every frame dataset is cut to the last complete frame (the length of
        /frames/t) and the front history to the points up to its time. Returns
        (writer, driver.Restart at that frame), or (writer, None) when not even the
        first frame is complete (then the file is emptied of frames and fronts).
        Raises ValueError when the file does not hold a run of this scene.
        """
        import jax.numpy as jnp

        from jaxsph.driver import Restart
        from jaxsph.state import State

        self = cls.__new__(cls)
        c = scene.config
        self.path, self.dim = path, c.dim
        self.gauge_names = [g.name for g in scene.gauges]
        try:
            self.f = h5py.File(path, "r+")
        except OSError as e:
            raise ValueError(f"cannot open {path} to resume it: {e}") from None
        f = self.f
        if "frames/step" not in f or "frames/config" not in f:
            self.close()
            raise ValueError(f"{path} holds no restart data (not written by jaxsph run)")
        if sorted(f.get("gauges", {})) != sorted(self.gauge_names):
            self.close()
            raise ValueError(f"{path} does not record the gauges of this scene")
        pos = f["frames/position"]
        n_points = c.n_fluid + c.n_wall + c.n_solid
        precision = scene.meta.get("precision", str(np.dtype(scene.dtype)))
        if (pos.shape[1:] != (n_points, c.dim) or pos.dtype != np.dtype(scene.dtype)
                or f.attrs.get("precision", precision) != precision):  # fmt: skip
            self.close()
            raise ValueError(
                f"{path} does not hold a run of this scene (particles or precision differ)"
            )
        n = _complete_frames(f)
        for k in _RESTART_DATA:
            f[f"frames/{k}"].resize(n, axis=0)
        if n == 0:
            self._cut_front(0)
            f.flush()
            return self, None
        t_last, step = float(f["frames/t"][n - 1]), int(f["frames/step"][n - 1])
        self._cut_front(int(np.searchsorted(f["front/t"][:], t_last + 0.5 * c.dt)))
        f.flush()
        self.write_xdmf()
        row = f["frames/config"][n - 1]
        grown = dict(zip(CONFIG_COLUMNS, (int(v) for v in row), strict=False))
        config = c.replace(**grown, ghost_caps=tuple(int(v) for v in row[len(CONFIG_COLUMNS) :]))
        # Each array in the scene's own dtype for it (precision 'mixed' holds the
        # velocity in float32 under float64 positions and densities).
        state = State(*(jnp.asarray(f[f"frames/{k}"][n - 1, : c.n_fluid],
                                    getattr(scene.state, k).dtype)
                        for k in ("position", "velocity", "density")))  # fmt: skip
        restart = Restart(
            state=state,
            step=step,
            config=config,
            dt_ratios=f["frames/dt_ratios"][n - 1],
            front_t=f["front/t"][:],
            front_x=f["front/x"][:],
            gauges=np.stack([f[f"gauges/{g}/value"][:] for g in self.gauge_names], axis=1)
            if self.gauge_names
            else None,
        )
        return self, restart

    def _cut_front(self, n: int) -> None:
        series = [f"gauges/{g}/{k}" for g in self.gauge_names for k in ("t", "value")]
        for k in ("front/t", "front/x", *series):
            self.f[k].resize(min(n, self.f[k].shape[0]), axis=0)

    def set_attrs(self, **attrs) -> None:
        for k, v in attrs.items():
            self.f.attrs[k] = v
        self.f.flush()

    @staticmethod
    def _append(ds, values) -> None:
        values = np.asarray(values)
        n0 = ds.shape[0]
        ds.resize(n0 + values.shape[0], axis=0)
        ds[n0:] = values

    def add_front(self, t, x, *, gauges=None) -> None:
        """Append front samples: times t (M,) s, fronts x (M,) m and, where the scene
        has gauges, their values (M, G) in the order of scene.gauges."""
        self._append(self.f["front/t"], t)
        self._append(self.f["front/x"], x)
        for i, name in enumerate(self.gauge_names):
            self._append(self.f[f"gauges/{name}/t"], t)
            self._append(self.f[f"gauges/{name}/value"], np.asarray(gauges)[:, i])
        self.f.flush()

    def add_frame(
        self, t: float, *, position, velocity, density, pressure, step: int, config, dt_ratios
    ) -> None:
        """Append a frame: (N, d) position (m) and velocity (m/s), (N,) density (kg/m^3)
        and pressure (Pa) of every point; the step it was reached at, the Config in
        force (its grown capacities) and the largest dt / limit so far (3,). The
        arrays are flushed before the time is written, so a frame whose time is in
        /frames/t is complete."""
        for name, v in zip(FRAME_ARRAYS, (position, velocity, density, pressure), strict=True):
            ds = self.f[f"frames/{name}"]
            self._append(ds, np.asarray(v, ds.dtype)[None])
        self._append(self.f["frames/step"], [step])
        self._append(self.f["frames/config"], _config_row(config)[None])
        self._append(self.f["frames/dt_ratios"], np.asarray(dt_ratios, float)[None])
        self.f.flush()
        self._append(self.f["frames/t"], [t])
        self.f.flush()
        self.write_xdmf()

    def write_xdmf(self) -> None:
        """Rewrite the XDMF index (small) next to the HDF5 file."""
        times = self.f["frames/t"][:]
        n, d, nf = self.f["frames/position"].shape[1], self.dim, len(times)
        h5 = os.path.basename(self.path)
        grids = []
        for i, t in enumerate(times):
            attrs = ""
            for name, kind in (
                ("velocity", "Vector"),
                ("density", "Scalar"),
                ("pressure", "Scalar"),
            ):
                if kind == "Vector":
                    dims, r, full = f"{n} {d}", 3, f"{nf} {n} {d}"
                    start, stride, count = f"{i} 0 0", "1 1 1", f"1 {n} {d}"
                else:
                    dims, r, full = f"{n}", 2, f"{nf} {n}"
                    start, stride, count = f"{i} 0", "1 1", f"1 {n}"
                attrs += XDMF_ATTR.format(
                    name=name,
                    kind=kind,
                    dims=dims,
                    r=r,
                    start=start,
                    stride=stride,
                    count=count,
                    full=full,
                    h5=h5,
                )
            grids.append(
                XDMF_FRAME.format(
                    i=i, t=t, n=n, d=d, f=nf, h5=h5, attrs=attrs, geom="XY" if d == 2 else "XYZ"
                )
            )
        text = (
            '<?xml version="1.0" ?>\n<Xdmf Version="3.0">\n  <Domain>\n'
            '  <Grid Name="frames" GridType="Collection" CollectionType="Temporal">\n'
            + "".join(grids)
            + "  </Grid>\n  </Domain>\n</Xdmf>\n"
        )
        xdmf = os.path.splitext(self.path)[0] + ".xdmf"
        tmp = xdmf + ".tmp"
        with open(tmp, "w") as fh:
            fh.write(text)
        os.replace(tmp, xdmf)

    def close(self) -> None:
        if self.f:
            self.f.close()
            self.f = None


def _root_attr(path: str, name: str):
    """The root attribute ``name`` of the HDF5 file ``path`` (None where it has none)."""
    try:
        with h5py.File(path, "r", locking=False) as f:
            return f.attrs.get(name)
    except OSError as e:
        raise ValueError(f"cannot read {path}: {e}") from None


def run_args(path: str) -> dict:
    """The command-line options a run was started with (the ``run_args`` attribute).
    Raises ValueError, naming the problem, when ``path`` is not such a file."""
    if not os.path.isfile(path):
        raise ValueError(f"no such file to resume: {path}")
    text = _root_attr(path, "run_args")
    if text is None:
        raise ValueError(f"{path} does not say how it was run (no run_args attribute)")
    return json.loads(text)


def case_text(path: str) -> str:
    """The case file's text that a run was set up from (the ``case_toml`` attribute).
    Raises ValueError, naming the problem, when ``path`` holds none."""
    text = _root_attr(path, "case_toml")
    if text is None:
        raise ValueError(f"{path} was not run from a case file (no case_toml attribute)")
    return _plain(text)


@dataclasses.dataclass(frozen=True)
class Run:
    """A run read back from its HDF5 file (``read``): F complete frames of N points,
    the fluid first (kind 0) and then the wall particles (kind 1).

    attrs: the file's attributes (scene, model, dim, dx, dt, params, ...), plain Python
    values; t: (F,) s; position, velocity: (F, N, d) m, m/s; density, pressure:
    (F, N) kg/m^3, Pa; kind: (N,) 0 fluid, 1 wall; step: (F,) steps taken;
    front_t, front_x: the surge-front history (s, m from the left wall's inner face);
    gauges: {name: Gauge}, the gauges' series.
    """

    path: str
    attrs: dict
    t: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    density: np.ndarray
    pressure: np.ndarray
    kind: np.ndarray
    step: np.ndarray
    front_t: np.ndarray
    front_x: np.ndarray
    gauges: dict = dataclasses.field(default_factory=dict)

    @property
    def case_toml(self) -> str | None:
        """The full text of the case file the run was set up from (None: a built-in
        scene run from its options)."""
        return self.attrs.get("case_toml")

    @property
    def n_frames(self) -> int:
        return len(self.t)

    @property
    def n_fluid(self) -> int:
        return int(np.sum(self.kind == 0))

    def fluid(self, name: str) -> np.ndarray:
        """The fluid rows of a frame array (``"position"``, ``"velocity"``,
        ``"density"`` or ``"pressure"``): (F, n_fluid, ...)."""
        if name not in FRAME_ARRAYS:
            raise ValueError(f"no frame array {name!r}; choose one of {', '.join(FRAME_ARRAYS)}")
        return getattr(self, name)[:, self.kind == 0]

    def frame(self, t: float) -> int:
        """The index of the frame nearest to time ``t`` (s)."""
        return int(np.argmin(np.abs(self.t - t)))


@dataclasses.dataclass(frozen=True)
class Gauge:
    """A gauge's series read back (Run.gauges): its kind ('pressure', 'height' or
    'front'), position (d,) m (a front: the unit vector it runs along), times t (M,) s
    and values (M,) in Pa or m; attrs: all its attributes."""

    kind: str
    position: np.ndarray
    t: np.ndarray
    value: np.ndarray
    attrs: dict

    @classmethod
    def read(cls, group, *, t_last: float, dt: float) -> Gauge:
        """The series in an HDF5 group, up to the last complete frame at t_last (s)."""
        t = group["t"][:]
        keep = t <= t_last + 0.5 * dt
        attrs = {k: _plain(v) for k, v in group.attrs.items()}
        return cls(kind=attrs["kind"], position=np.asarray(attrs["position"]), t=t[keep],
                   value=group["value"][:][keep], attrs=attrs)  # fmt: skip


def _plain(v):
    if isinstance(v, bytes):
        return v.decode()
    return v.item() if isinstance(v, np.generic) else v


def read(path: str) -> Run:
    """Read a run's HDF5 file (written by ``jaxsph run`` or a Writer) into memory.

    Only complete frames are read (a frame is complete once /frames/t holds its time),
    so the file of an interrupted run reads as the frames it finished. Frames keep
    the run's precision (float32 or float64).
    """
    if os.path.isdir(path):
        raise ValueError(f"cannot read {path}: it is a folder, not a run file")
    if not os.path.exists(path):
        raise ValueError(f"cannot read {path}: no such file")
    try:
        f = h5py.File(path, "r", locking=False)
    except OSError as e:  # h5py's message can span lines: keep it to one
        raise ValueError(f"cannot read {path}: {' '.join(str(e).split())}") from None
    with f:
        need = ("frames/t", "front/t", "front/x", "particles/kind")
        missing = [f"/{k}" for k in need if k not in f]
        if "dt" not in f.attrs:
            missing.append("dt attribute")
        if missing:
            raise ValueError(f"{path} is not a jaxsph run file (no {missing[0]})")
        t = f["frames/t"][:]
        n = len(t)
        arrays = {k: f[f"frames/{k}"][:n] for k in (*FRAME_ARRAYS, "step") if f"frames/{k}" in f}
        front_t = f["front/t"][:]
        dt = float(f.attrs["dt"])
        keep = front_t <= (t[-1] if n else -np.inf) + 0.5 * dt
        return Run(
            path=path,
            attrs={k: _plain(v) for k, v in f.attrs.items()},
            t=t,
            kind=f["particles/kind"][:],
            step=arrays.pop("step") if "step" in arrays else np.round(t / dt).astype(np.int64),
            front_t=front_t[keep],
            front_x=f["front/x"][:][keep],
            gauges={
                name: Gauge.read(g, t_last=t[-1] if n else -np.inf, dt=dt)
                for name, g in f.get("gauges", {}).items()
            },  # fmt: skip
            **arrays,
        )


def strict_json(obj):
    """obj with every NaN or infinite float as None, so that it is standard JSON."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: strict_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict_json(v) for v in obj]
    return obj


def write_json(path: str, obj, *, indent: int = 2) -> None:
    """Write obj to path as standard JSON (NaN and infinities as null), replacing it."""
    with open(path, "w") as fh:
        json.dump(strict_json(obj), fh, indent=indent, allow_nan=False)
