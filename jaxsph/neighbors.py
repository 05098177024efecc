"""Fixed-capacity cell-list neighbour search (Hockney & Eastwood link cells).

``build_table`` is jit-compatible and has static shapes: every cell holds at most
``cell_cap`` points and every query particle at most ``k_cap`` neighbours. Both
limits are checked inside the compiled code and reported as flags (never silently
truncated); the host then grows the capacity and re-runs (see driver.py).

The table is built with the cutoff ``r_list = 2h + skin`` and reused for
``rebuild_every`` steps; integrate.py checks that no particle moved more than
skin / 2 since the build, so no pair inside 2h can be missing.
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxsph.state import Grid

#: Bits of the overflow word that build_table and the integrator return.
CELL_OVERFLOW = 1
NEIGHBOR_OVERFLOW = 2
SKIN_EXCEEDED = 4
GHOST_OVERFLOW = 8


class Table(NamedTuple):
    """Neighbour table of the query (fluid) particles.

    index: (Nq, K) int32 indices into the point array; padding entries repeat the
        query's own index. mask: (Nq, K) bool, True for real neighbours.
    count: (Nq,) neighbours found before truncation. flags: int32 overflow bitmask.
    wall: (Nq, K) bool, True where the partner is a wall particle (index in
    [wall_lo, wall_hi)). ghosts: (G,) the fluid parent of each ghost slot
    (boundary.ghost_parents), fixed with the table; empty without mirror planes.
    """

    index: jax.Array
    mask: jax.Array
    wall: jax.Array
    count: jax.Array
    flags: jax.Array
    ghosts: jax.Array


def make_grid(lo, hi, cell: float) -> Grid:
    """A grid of cubic cells of side ``cell`` covering the box [lo, hi]."""
    lo = np.asarray(lo, dtype=float)
    hi = np.asarray(hi, dtype=float)
    shape = np.maximum(np.ceil((hi - lo) / cell).astype(int), 1)
    return Grid(
        lo=tuple(float(v) for v in lo), cell=float(cell), shape=tuple(int(s) for s in shape)
    )


def cell_coords(points, grid: Grid):
    """Integer cell coordinates (P, d), clipped into the grid.

    Clipping is a contraction, so two points closer than one cell side still land in
    the same or adjacent cells: a point outside the grid keeps all its neighbours
    (the crowding it causes in edge cells is caught by the cell-capacity check).
    """
    lo = jnp.asarray(grid.lo, dtype=points.dtype)
    c = jnp.floor((points - lo) / grid.cell).astype(jnp.int32)
    return jnp.clip(c, 0, jnp.asarray(grid.shape, dtype=jnp.int32) - 1)


def _ravel(c, shape):
    flat = c[..., 0]
    for axis in range(1, len(shape)):
        flat = flat * shape[axis] + c[..., axis]
    return flat


def build_table(
    points,
    n_query: int,
    *,
    grid: Grid,
    r_cut: float,
    cell_cap: int,
    k_cap: int,
    wall_range: tuple[int, int] = (0, 0),
    query_start=0,
    active=None,
) -> Table:
    """Neighbours within ``r_cut`` of points query_start ... query_start + n_query - 1,
    among all points.

    points: (P, d) positions in m. query_start may be traced (a shard's offset).
    active: optional (P,) bool; inactive points are left out of every cell (and so of
    every neighbour set). The returned ``ghosts`` field is empty; callers fill it.
    Candidates come from the 3^d cells around each query; they are filtered by distance
    here, once per rebuild, so the force loops only see the (Nq, k_cap) table.
    """
    dim = points.shape[1]
    n_points = points.shape[0]
    coords = cell_coords(points, grid)
    cid = _ravel(coords, grid.shape)
    if active is not None:  # inactive points go to a spare cell past the last one
        cid = jnp.where(active, cid, grid.n_cells)
    order = jnp.argsort(cid)
    counts = jnp.zeros(grid.n_cells + 1, jnp.int32).at[cid].add(1)[: grid.n_cells]
    starts = jnp.cumsum(counts) - counts
    flags = jnp.where(jnp.max(counts) > cell_cap, CELL_OVERFLOW, 0)

    offsets = jnp.asarray(list(itertools.product((-1, 0, 1), repeat=dim)), dtype=jnp.int32)
    q_coords = jax.lax.dynamic_slice_in_dim(coords, query_start, n_query)
    q_points = jax.lax.dynamic_slice_in_dim(points, query_start, n_query)
    qc = q_coords[:, None, :] + offsets[None]  # (Nq, 3^d, d)
    inside = jnp.all((qc >= 0) & (qc < jnp.asarray(grid.shape)), axis=-1)
    qcid = _ravel(jnp.clip(qc, 0, jnp.asarray(grid.shape) - 1), grid.shape)
    slot = jnp.arange(cell_cap, dtype=jnp.int32)
    pos = starts[qcid][..., None] + slot  # (Nq, 3^d, cap)
    ok = inside[..., None] & (slot < counts[qcid][..., None])
    cand = order[jnp.clip(pos, 0, n_points - 1)].reshape(n_query, -1).astype(jnp.int32)
    ok = ok.reshape(n_query, -1)

    rows = jnp.arange(n_query, dtype=jnp.int32)
    ids = rows + query_start
    d = q_points[:, None, :] - points[cand]
    ok &= (jnp.sum(d * d, axis=-1) < r_cut * r_cut) & (cand != ids[:, None])

    count = jnp.sum(ok, axis=1, dtype=jnp.int32)
    flags |= jnp.where(jnp.max(count) > k_cap, NEIGHBOR_OVERFLOW, 0)
    # Compact the accepted candidates into the first k_cap columns; the rest go to a
    # discard column k_cap that is dropped.
    col = jnp.cumsum(ok, axis=1) - 1
    col = jnp.where(ok & (col < k_cap), col, k_cap)
    index = jnp.broadcast_to(ids[:, None], (n_query, k_cap + 1)).astype(jnp.int32)
    index = index.at[rows[:, None], col].set(cand)[:, :k_cap]
    mask = jnp.arange(k_cap)[None, :] < jnp.minimum(count, k_cap)[:, None]
    wall = mask & (index >= wall_range[0]) & (index < wall_range[1])
    return Table(index=index, mask=mask, wall=wall, count=count,
                 flags=flags.astype(jnp.int32), ghosts=jnp.zeros(0, jnp.int32))  # fmt: skip


def brute_force(points, n_query: int, r_cut: float) -> list[set[int]]:
    """Reference neighbour sets by all-pairs distances, in numpy (for tests)."""
    p = np.asarray(points, dtype=float)
    d2 = np.sum((p[:n_query, None, :] - p[None, :, :]) ** 2, axis=-1)
    out = []
    for i in range(n_query):
        js = np.nonzero(d2[i] < r_cut * r_cut)[0]
        out.append({int(j) for j in js if j != i})
    return out


def suggest_capacity(points, n_query: int, *, grid: Grid, r_cut: float, margin: float = 1.5):
    """Host-side choice of (cell_cap, k_cap) from a configuration, with a margin."""
    p = np.asarray(points, dtype=float)
    c = np.clip(
        np.floor((p - np.asarray(grid.lo)) / grid.cell).astype(int), 0, np.asarray(grid.shape) - 1
    )
    flat = np.ravel_multi_index(c.T, grid.shape)
    cell_cap = int(np.bincount(flat).max())
    k = 0
    step = 256
    for i in range(0, n_query, step):
        d2 = np.sum((p[i : i + step, None, :] - p[None, :, :]) ** 2, axis=-1)
        k = max(k, int((d2 < r_cut * r_cut).sum(axis=1).max()) - 1)
    return int(np.ceil(cell_cap * margin)) + 2, int(np.ceil(k * margin)) + 2
