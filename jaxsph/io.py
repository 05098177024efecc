"""Incremental HDF5 output (with an XDMF index for ParaView).

Layout (also in the README):

    /                 attributes: scene, model, dim, dx, h, dt, t_end, g, H0, L, tank size,
                      every Params value, n_fluid, n_wall, n_steps, compile_s, run_s, version
    /front/t, /front/x          surge-front history (s, m from the inner face of the left wall)
    /frames/t                   (F,) s
    /frames/position, velocity  (F, N, d) m, m/s
    /frames/density, pressure   (F, N) kg/m^3, Pa
    /particles/kind             (N,) 0 fluid, 1 wall (walls are appended after the fluid)

Every append is flushed, so an interrupted run leaves a valid file with every frame
written so far.
"""

from __future__ import annotations

import os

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


class Writer:
    """Appends fronts and frames to an HDF5 file, flushing after each append."""

    def __init__(self, path: str, *, attrs: dict, kinds: np.ndarray, dim: int):
        self.path = path
        self.dim = dim
        self.f = h5py.File(path, "w")
        for k, v in attrs.items():
            self.f.attrs[k] = v
        self.f.create_dataset("particles/kind", data=kinds.astype(np.int8))
        n = len(kinds)
        mk = self.f.create_dataset
        mk("front/t", (0,), maxshape=(None,), dtype="f8", chunks=(1024,))
        mk("front/x", (0,), maxshape=(None,), dtype="f8", chunks=(1024,))
        mk("frames/t", (0,), maxshape=(None,), dtype="f8", chunks=(64,))
        for name, shape in (
            ("position", (n, dim)),
            ("velocity", (n, dim)),
            ("density", (n,)),
            ("pressure", (n,)),
        ):
            mk(
                f"frames/{name}",
                (0, *shape),
                maxshape=(None, *shape),
                dtype="f4",
                chunks=(1, *shape),
            )
        self.f.flush()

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

    def add_front(self, t, x) -> None:
        self._append(self.f["front/t"], t)
        self._append(self.f["front/x"], x)
        self.f.flush()

    def add_frame(self, t: float, *, position, velocity, density, pressure) -> None:
        for name, v in (
            ("position", position),
            ("velocity", velocity),
            ("density", density),
            ("pressure", pressure),
        ):
            self._append(self.f[f"frames/{name}"], np.asarray(v, np.float32)[None])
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
