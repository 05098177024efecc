"""Fixed-capacity cell-list neighbour search (Hockney & Eastwood link cells).

``build_table`` is jit-compatible and has static shapes: every cell holds at most
``cell_cap`` points and every query particle at most ``k_cap`` neighbours. Both
limits are checked inside the compiled code and reported as flags (never silently
truncated); the host then grows the capacity and re-runs (see driver.py).

Candidates come in *runs*: cells are numbered with the last axis fastest and points
are sorted by cell, so the 2R + 1 cells around a query along the last axis hold one
contiguous slice of the sorted points. A query scans (2R + 1)^(d-1) such runs, and
``cell_cap`` bounds the points in one run (not in one cell): a run's count varies
less than a cell's, so less of the candidate block is padding. With cells of side
r_cut / R (Grid.reach = R), R = 2 scans a (2.5 r_cut)^d box instead of (3 r_cut)^d.

The table is built with the cutoff ``r_list = 2h + skin`` and reused for
``rebuild_every`` steps; integrate.py checks that no particle moved more than
skin / 2 since the build, so no pair inside 2h can be missing.

Wall particles are not in the main table. They sit at dx / wall_beta along the tank
faces, so a row next to a wall has up to twice the partners of one in the bulk, and a
dense (N, K) table padded for the worst row costs every row that much. Instead
``build_wall_table`` lists, for the rows within r_cut of the walls (a fixed number of
row slots), their wall partners in a second, narrow table.
"""

from __future__ import annotations

import enum
import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxsph.state import Grid


class Overflow(enum.IntFlag):
    """Bits of the overflow word that build_table and the integrator return.

    Inside jit the word is an int32 array; on the host ``Overflow(int(flags))`` names
    its bits, and ``str()`` prints them by their module-level names, e.g.
    ``NEIGHBOR_OVERFLOW|SKIN_EXCEEDED`` (``none`` when no bit is set).
    """

    CELL = 1  #: a run of cells holds more points than cell_cap
    NEIGHBOR = 2  #: a fluid row has more partners than k_cap
    SKIN_EXCEEDED = 4  #: a particle moved more than half the skin since the table's build
    GHOST = 8  #: an image has more mirror ghosts than its ghost slots
    WALL_ROWS = 16  #: more fluid rows lie near the walls than the wall table's rows
    WALL_NEIGHBOR = 32  #: a row near the walls has more wall partners than kw_cap
    SOLID_NEIGHBOR = 64  #: an obstacle's particle has more fluid partners than ks_cap

    def __str__(self) -> str:
        names = [_LABELS[bit] for bit in type(self) if bit in self]
        return "|".join(names) if names else "none"

    def __format__(self, spec: str) -> str:
        return str(self) if not spec else int.__format__(self, spec)


_LABELS = {
    Overflow.CELL: "CELL_OVERFLOW",
    Overflow.NEIGHBOR: "NEIGHBOR_OVERFLOW",
    Overflow.SKIN_EXCEEDED: "SKIN_EXCEEDED",
    Overflow.GHOST: "GHOST_OVERFLOW",
    Overflow.WALL_ROWS: "WALL_ROWS_OVERFLOW",
    Overflow.WALL_NEIGHBOR: "WALL_NEIGHBOR_OVERFLOW",
    Overflow.SOLID_NEIGHBOR: "SOLID_NEIGHBOR_OVERFLOW",
}

CELL_OVERFLOW = Overflow.CELL
NEIGHBOR_OVERFLOW = Overflow.NEIGHBOR
SKIN_EXCEEDED = Overflow.SKIN_EXCEEDED
GHOST_OVERFLOW = Overflow.GHOST
WALL_ROWS_OVERFLOW = Overflow.WALL_ROWS
WALL_NEIGHBOR_OVERFLOW = Overflow.WALL_NEIGHBOR
SOLID_NEIGHBOR_OVERFLOW = Overflow.SOLID_NEIGHBOR


class Table(NamedTuple):
    """Neighbour table of the query (fluid) particles.

    index: (Nq, K) int32 indices into the point array; padding entries repeat the
        query's own index. mask: (Nq, K) bool, True for real neighbours.
    count: (Nq,) neighbours found before truncation. flags: int32 overflow bitmask.
    ghosts: (G,) the fluid parent of each ghost slot (boundary.ghost_parents), fixed
    with the table; empty without mirror planes.
    wall_rows: (R,) query rows that may have wall partners (slots left over hold rows
    with no wall nearby and an empty mask); wall_index (R, Kw): indices into the wall array;
    wall_mask (R, Kw): True for real wall partners (see build_wall_table).
    solid_index, solid_mask: (Ns, Ks) the fluid partners (indices into the point array)
    of each obstacle particle, from which its density and pressure follow
    (boundary.solid_density); None without obstacles.
    """

    index: jax.Array
    mask: jax.Array
    count: jax.Array
    flags: jax.Array
    ghosts: jax.Array
    wall_rows: jax.Array
    wall_index: jax.Array
    wall_mask: jax.Array
    solid_index: jax.Array | None = None
    solid_mask: jax.Array | None = None


def make_grid(lo, hi, r_cut: float, *, reach: int = 1) -> Grid:
    """A grid of cubic cells of side r_cut / reach covering the box [lo, hi]: a query
    finds every point within r_cut in the ``reach`` cells on each side of its own."""
    lo = np.asarray(lo, dtype=float)
    hi = np.asarray(hi, dtype=float)
    cell = r_cut / reach
    shape = np.maximum(np.ceil((hi - lo) / cell).astype(int), 1)
    return Grid(lo=tuple(float(v) for v in lo), cell=float(cell),
                shape=tuple(int(s) for s in shape), reach=int(reach))  # fmt: skip


def cell_coords(points, grid: Grid):
    """Integer cell coordinates (P, d), clipped into the grid.

    Clipping is a contraction, so two points closer than r_cut still land within
    ``reach`` cells of each other: a point outside the grid keeps all its neighbours
    (the crowding it causes in edge cells is caught by the capacity check).
    """
    lo = jnp.asarray(grid.lo, dtype=points.dtype)
    c = jnp.floor((points - lo) / grid.cell).astype(jnp.int32)
    return jnp.clip(c, 0, jnp.asarray(grid.shape, dtype=jnp.int32) - 1)


def _ravel(c, shape):
    flat = c[..., 0]
    for axis in range(1, len(shape)):
        flat = flat * shape[axis] + c[..., axis]
    return flat


def _window(values, grid: Grid, op, fill):
    """(n_cells, ...) per-cell values reduced by ``op`` over each cell's run: the cells
    within ``reach`` of it along the last axis (past the grid edge: ``fill``)."""
    r, n, axis = grid.reach, grid.shape[-1], len(grid.shape) - 1
    a = values.reshape(grid.shape + values.shape[1:])
    pad = [(0, 0)] * a.ndim
    pad[axis] = (r, r)
    a = jnp.pad(a, pad, constant_values=fill)
    out = jax.lax.slice_in_dim(a, 0, n, axis=axis)
    for k in range(1, 2 * r + 1):
        out = op(out, jax.lax.slice_in_dim(a, k, k + n, axis=axis))
    return out.reshape(values.shape)


class _Cells(NamedTuple):
    order: jax.Array  # point indices sorted by cell
    starts: jax.Array  # (n_cells,) first slot of each cell in ``order``
    run_counts: jax.Array  # (n_cells,) points in the run centred on each cell


def _bin(points, grid: Grid, active=None) -> _Cells:
    """Sort points into cells; inactive points go to a spare cell past the last one."""
    cid = _ravel(cell_coords(points, grid), grid.shape)
    if active is not None:
        cid = jnp.where(active, cid, grid.n_cells)
    counts = jnp.zeros(grid.n_cells + 1, jnp.int32).at[cid].add(1)[: grid.n_cells]
    order = stable_order(cid, grid.n_cells + 1)
    return _Cells(order, jnp.cumsum(counts) - counts, _window(counts, grid, jnp.add, 0))


def stable_order(keys, n_keys: int):
    """A stable argsort of int ``keys`` in [0, n_keys), (n,) int32.

    Sorting the combined keys key * n + i alone (no payload) and taking i back out is
    4x faster than argsort on XLA's CPU backend (2D nx = 40, 7105 points: 0.15 against
    0.65 ms); argsort remains for keys that would overflow int32.
    """
    n = keys.shape[0]
    if n_keys * n < 2**31:
        return jnp.sort(keys.astype(jnp.int32) * n + jnp.arange(n, dtype=jnp.int32)) % n
    return jnp.argsort(keys, stable=True).astype(jnp.int32)


class _Runs(NamedTuple):
    centre: jax.Array  # (Nq, M) flat id of the cell each run is centred on
    first: jax.Array  # (Nq, M) flat id of the run's first cell
    inside: jax.Array  # (Nq, M) bool: the run's row of cells lies inside the grid


def _runs(q_points, grid: Grid) -> _Runs:
    """The (2 reach + 1)^(d-1) runs around each query point."""
    dim = q_points.shape[1]
    r = grid.reach
    lead = list(itertools.product(range(-r, r + 1), repeat=dim - 1))
    offsets = jnp.asarray([o + (0,) for o in lead], dtype=jnp.int32).reshape(-1, dim)
    qc = cell_coords(q_points, grid)[:, None, :] + offsets[None]
    shape = jnp.asarray(grid.shape)
    inside = jnp.all((qc >= 0) & (qc < shape), axis=-1)
    qc = jnp.clip(qc, 0, shape - 1)
    centre = _ravel(qc, grid.shape)
    first = centre - jnp.minimum(qc[..., -1], r)
    return _Runs(centre, first, inside)


def _candidates(cells: _Cells, runs: _Runs, cap: int):
    """Point indices (Nq, M * cap) in the runs around each query, and which slots are
    filled."""
    slot = jnp.arange(cap, dtype=jnp.int32)
    pos = cells.starts[runs.first][..., None] + slot
    ok = runs.inside[..., None] & (slot < cells.run_counts[runs.centre][..., None])
    n = cells.order.shape[0]
    nq = runs.first.shape[0]
    cand = cells.order[jnp.clip(pos, 0, n - 1)].reshape(nq, -1).astype(jnp.int32)
    return cand, ok.reshape(nq, -1)


def _compact(cand, ok, k_cap: int, fill):
    """The accepted candidates of each row in its first k_cap columns, in order: (index,
    mask, count before truncation). Empty columns hold ``fill`` (Nq,).

    Without a prefix sum over the candidates or a scatter (XLA's CPU backend runs the
    row cumsum as a reduce-window and the scatter one element at a time: 1.9 ms for
    3200 x 120 candidates, 63 ms for the 3D slab's 3200 x 1746): the accepted flags
    are packed into 32-bit words, and each output slot k finds its word by a binary
    search on the words' running bit counts, then its bit by a binary search on the
    bit counts below it (0.75 and 21 ms).
    """
    n, c = cand.shape
    n_words = -(-c // 32)
    row0 = jnp.arange(n, dtype=jnp.int32)[:, None]

    def take(a, i):  # a[row, i[row, k]]: one flat gather
        return a.reshape(-1)[i + row0 * a.shape[1]]

    okp = jnp.pad(ok, ((0, 0), (0, 32 * n_words - c))).reshape(n, n_words, 32)
    bit = jnp.uint32(1) << jnp.arange(32, dtype=jnp.uint32)
    words = jnp.sum(jnp.where(okp, bit, jnp.uint32(0)), axis=2, dtype=jnp.uint32)
    per_word = jax.lax.population_count(words).astype(jnp.int32)
    upto = jnp.cumsum(per_word, axis=1)  # accepted in words 0..w
    count = upto[:, -1]
    k = jnp.broadcast_to(jnp.arange(k_cap, dtype=jnp.int32), (n, k_cap))
    # The word of slot k: the number of words with upto <= k.
    lo, hi = jnp.zeros_like(k), jnp.full_like(k, n_words)
    for _ in range(n_words.bit_length()):
        mid = (lo + hi) // 2
        go = (mid < n_words) & (take(upto, jnp.minimum(mid, n_words - 1)) <= k)
        lo, hi = jnp.where(go, mid + 1, lo), jnp.where(go, hi, mid)
    w = jnp.minimum(lo, n_words - 1)
    x = take(words, w)
    m = k - take(upto, w) + take(per_word, w)  # slot k is bit number m of word w
    # Its position: the largest p with popcount(x & (2^p - 1)) <= m.
    p = jnp.zeros_like(k)
    for step in (16, 8, 4, 2, 1):
        t = p + step
        below = jax.lax.population_count(x & ((jnp.uint32(1) << t.astype(jnp.uint32)) - 1))
        p = jnp.where(below.astype(jnp.int32) <= m, t, p)
    mask = k < jnp.minimum(count, k_cap)[:, None]
    index = jnp.where(mask, take(cand, jnp.minimum(32 * w + p, c - 1)), fill[:, None])
    return index, mask, count


def _within(q, points, cand, r_cut: float):
    """(Nq, C) bool: candidate ``cand`` of each query lies within r_cut of it. One
    gather per coordinate, so the (Nq, C) arrays keep C as the vectorised axis."""
    r2 = sum((q[:, i : i + 1] - points[:, i][cand]) ** 2 for i in range(q.shape[1]))
    return r2 < r_cut * r_cut


def build_table(
    points,
    n_query: int,
    *,
    grid: Grid,
    r_cut: float,
    cell_cap: int,
    k_cap: int,
    query_start=0,
    active=None,
) -> Table:
    """Neighbours within ``r_cut`` of points query_start ... query_start + n_query - 1,
    among all points.

    points: (P, d) positions in m. query_start may be traced (a shard's offset).
    active: optional (P,) bool; inactive points are left out of every cell (and so of
    every neighbour set). The returned ``ghosts`` and wall fields are empty; callers
    fill them. Candidates come from the runs of cells around each query (at most
    ``cell_cap`` points per run, else CELL_OVERFLOW); they are filtered
    by distance here, once per rebuild, so the force loops only see the (Nq, k_cap)
    table.
    """
    cells = _bin(points, grid, active)
    flags = jnp.where(jnp.max(cells.run_counts) > cell_cap, CELL_OVERFLOW, 0)
    q_points = jax.lax.dynamic_slice_in_dim(points, query_start, n_query)
    cand, ok = _candidates(cells, _runs(q_points, grid), cell_cap)
    ids = jnp.arange(n_query, dtype=jnp.int32) + query_start
    ok &= _within(q_points, points, cand, r_cut) & (cand != ids[:, None])
    index, mask, count = _compact(cand, ok, k_cap, ids)
    flags |= jnp.where(jnp.max(count) > k_cap, NEIGHBOR_OVERFLOW, 0)
    empty = jnp.zeros((0,), jnp.int32)
    return Table(index=index, mask=mask, count=count, flags=flags.astype(jnp.int32),
                 ghosts=empty, wall_rows=empty, wall_index=jnp.zeros((0, 1), jnp.int32),
                 wall_mask=jnp.zeros((0, 1), bool))  # fmt: skip


def build_wall_table(q_points, walls, *, grid: Grid, r_cut: float, cell_cap: int,
                     rows_cap: int, k_cap: int):  # fmt: skip
    """Wall partners within ``r_cut`` of the query points: (rows (R,), index (R, k_cap)
    into ``walls``, mask (R, k_cap), flags).

    A query is a candidate row when it lies within r_cut of the bounding box of the
    wall particles of one of the runs of cells around it (a bound that is tight along
    a face, so few rows without partners take a slot); the first ``rows_cap``
    candidates get a row (WALL_ROWS_OVERFLOW if there are more), each with at most
    ``k_cap`` partners (WALL_NEIGHBOR_OVERFLOW). The slots left over hold rows with no
    wall nearby and an empty mask. cell_cap bounds the wall particles per run
    (CELL_OVERFLOW; walls do not move, so the scene sizes it exactly).
    """
    n_query = q_points.shape[0]
    cells = _bin(walls, grid)
    flags = jnp.where(jnp.max(cells.run_counts) > cell_cap, CELL_OVERFLOW, 0)
    runs = _runs(q_points, grid)
    near = _near_walls(q_points, walls, grid, runs, r_cut)
    if rows_cap >= n_query:
        rows = jnp.arange(n_query, dtype=jnp.int32)
        rows_cap = n_query
    else:
        rows = stable_order(~near, 2)[:rows_cap]
        flags |= jnp.where(jnp.sum(near) > rows_cap, WALL_ROWS_OVERFLOW, 0)
    cand, ok = _candidates(cells, _Runs(*(a[rows] for a in runs)), cell_cap)
    ok &= _within(q_points[rows], walls, cand, r_cut) & near[rows][:, None]
    index, mask, count = _compact(cand, ok, k_cap, jnp.zeros(rows_cap, jnp.int32))
    flags |= jnp.where(jnp.max(count) > k_cap, WALL_NEIGHBOR_OVERFLOW, 0)
    return rows, index, mask, flags.astype(jnp.int32)


def brute_force(points, n_query: int, r_cut: float) -> list[set[int]]:
    """Reference neighbour sets by all-pairs distances, in numpy (for tests)."""
    p = np.asarray(points, dtype=float)
    d2 = np.sum((p[:n_query, None, :] - p[None, :, :]) ** 2, axis=-1)
    out = []
    for i in range(n_query):
        js = np.nonzero(d2[i] < r_cut * r_cut)[0]
        out.append({int(j) for j in js if j != i})
    return out


def _host_run_max(points, grid: Grid) -> int:
    """The most points in one run of cells (numpy; the count _bin checks)."""
    c = np.floor((np.asarray(points, float) - np.asarray(grid.lo)) / grid.cell).astype(int)
    c = np.clip(c, 0, np.asarray(grid.shape) - 1)
    counts = np.bincount(np.ravel_multi_index(c.T, grid.shape), minlength=grid.n_cells)
    return int(jnp.max(_window(jnp.asarray(counts), grid, jnp.add, 0)))


def _max_within(q, p, r_cut: float) -> int:
    """The most points of ``p`` within r_cut of one point of ``q`` (numpy, in blocks)."""
    k = 0
    for i in range(0, q.shape[0], 256):
        d2 = np.sum((q[i : i + 256, None, :] - p[None, :, :]) ** 2, axis=-1)
        k = max(k, int((d2 < r_cut * r_cut).sum(axis=1).max()))
    return k


def suggest_capacity(points, n_query: int, *, grid: Grid, r_cut: float, margin: float = 1.5):
    """Host-side choice of (cell_cap, k_cap) from a configuration, with a margin."""
    p = np.asarray(points, dtype=float)
    k = _max_within(p[:n_query], p, r_cut) - 1  # not counting the point itself
    return int(np.ceil(_host_run_max(p, grid) * margin)) + 2, int(np.ceil(k * margin)) + 2


def _near_walls(q_points, walls, grid: Grid, runs: _Runs, r_cut: float):
    """(Nq,) bool: within r_cut of the box bounding some run's wall particles."""
    cid = _ravel(cell_coords(walls, grid), grid.shape)
    big = jnp.finfo(walls.dtype).max
    lo = jnp.full((grid.n_cells, walls.shape[1]), big, walls.dtype).at[cid].min(walls)
    hi = jnp.full((grid.n_cells, walls.shape[1]), -big, walls.dtype).at[cid].max(walls)
    lo = _window(lo, grid, jnp.minimum, big)[runs.centre]
    hi = _window(hi, grid, jnp.maximum, -big)[runs.centre]
    x = q_points[:, None, :]
    gap = jnp.maximum(jnp.maximum(lo - x, x - hi), 0.0)
    gap = jnp.minimum(gap, 2.0 * r_cut)  # empty runs (lo = +big) stay finite
    return jnp.any(runs.inside & (jnp.sum(gap * gap, axis=-1) < r_cut * r_cut), axis=1)


def suggest_wall_capacity(q_points, walls, *, grid: Grid, r_cut: float, margin: float = 2.0):
    """Host-side (cell_cap, rows_cap, k_cap) for build_wall_table: the exact wall
    particles per run (walls do not move), and the rows that may have wall partners
    and the partners per row now, with a margin (rows: ``margin``, and at least a
    quarter of the rows in 2D, half in 3D; partners: 1.3)."""
    w = np.asarray(walls, float)
    q = np.asarray(q_points, float)
    cell_cap = _host_run_max(w, grid)
    k = _max_within(q, w, r_cut)
    qj, wj = jnp.asarray(q), jnp.asarray(w)
    near = _near_walls(qj, wj, grid, _runs(qj, grid), r_cut)  # the test the build uses
    # Water spreading along a face brings rows near it that are not near it now, and an
    # overflow costs a re-run. In the 2D dam break (nx 10-40) the rows near a wall grew
    # 1.7 x from rest to t = 0.3 s (bed, then far wall): hence margin 2, and at least a
    # quarter of the rows get a slot in 2D. The 3D slab (4 particles across, the bed
    # and end walls as wall particles) overflowed 1.5 x its rows at rest (0.32 n)
    # within 0.3 s: half of them get a slot there.
    floor = q.shape[0] // (4 if q.shape[1] == 2 else 2)
    rows = min(q.shape[0], max(int(np.ceil(int(near.sum()) * margin)) + 8, floor))
    return cell_cap, rows, int(np.ceil(k * 1.3)) + 2
