"""Particles: structure-of-arrays storage, location by neighbour walking, X-IVAS streamline
integration, seeding and reseeding per sub-element.  Hot loops are numba kernels.

Sub-elements (the paper's section 4.1): each triangle is split into three regions, one around
each vertex, bounded by the two half edges at that vertex and the centroid.  A point lies in the
sub-element of vertex k exactly when its barycentric coordinate lambda_k is the largest.

Particle ids are global and rank-count independent: the particle seeded at step n in
sub-element s of mesh cell c at pattern point j has id ((n * 3 Nc) + 3 c + s) * 3 + j.
"""
import numpy as np
from numba import njit

# particle status during streamline integration and migration
ACTIVE, DONE, MIGRATE, UNLOCATED, OUTFLOW = 0, 1, 2, 3, 4
# results of a walk
FOUND, HIT_WALL, HIT_OPEN, HIT_HALO = 0, 1, 2, 3
MAX_WALK = 500

# barycentric points used for seeding sub-element s: (lambda_s, lambda_s+1, lambda_s+2)
PATTERN = np.array([[2 / 3, 1 / 6, 1 / 6], [0.45, 0.40, 0.15], [0.45, 0.15, 0.40]])

FIELDS = {"x": (np.float64, 2), "v": (np.float64, 2), "pid": (np.int64, 0), "cell": (np.int64, 0),
          "nsub": (np.int64, 0), "dts": (np.float64, 0), "status": (np.int64, 0)}


class Particles:
    """Structure of arrays: x, v (n, 2); pid, cell (local), nsub, dts, status (n,)."""

    def __init__(self, n=0, **arrays):
        for k, (dt, w) in FIELDS.items():
            shape = (n, w) if w else (n,)
            setattr(self, k, np.ascontiguousarray(arrays[k], dtype=dt) if k in arrays
                    else np.zeros(shape, dtype=dt))

    def __len__(self):
        return len(self.pid)

    def keep(self, mask):
        for k in FIELDS:
            setattr(self, k, np.ascontiguousarray(getattr(self, k)[mask]))

    def extend(self, other):
        for k in FIELDS:
            setattr(self, k, np.concatenate([getattr(self, k), getattr(other, k)]))

    def sort(self):
        """Order by id (makes reductions over particles independent of arrival order)."""
        self.keep(np.argsort(self.pid, kind="stable"))


# ----------------------------------------------------------------------------- numba kernels
@njit(cache=True, inline="always")
def _lam(bary, c, x, y, lam):
    for k in range(3):
        lam[k] = bary[c, k, 0] + bary[c, k, 1] * x + bary[c, k, 2] * y


@njit(cache=True)
def walk(c, x, y, bary, nbr, edge_kind, lam):
    """Walk from cell c towards (x, y) across the edge of most negative barycentric coordinate.

    Returns (result, cell): FOUND and the containing cell; HIT_WALL / HIT_OPEN and the last cell
    when the point lies beyond a wall / open boundary edge; HIT_HALO and the last local cell when
    the walk leaves this rank's cells.
    """
    for _ in range(MAX_WALK):
        _lam(bary, c, x, y, lam)
        k = 0
        if lam[1] < lam[k]:
            k = 1
        if lam[2] < lam[k]:
            k = 2
        if lam[k] >= -1e-12:
            return FOUND, c
        nb = nbr[c, k]
        if nb >= 0:
            c = nb
        elif nb == -1:
            return (HIT_OPEN if edge_kind[c, k] == 1 else HIT_WALL), c
        else:
            return HIT_HALO, c
    return HIT_WALL, c


@njit(cache=True, inline="always")
def _clamp(bary, points, cells, c, x, y, lam):
    """The point of cell c nearest in barycentric terms to (x, y): clip lambda >= 1e-6."""
    _lam(bary, c, x, y, lam)
    s = 0.0
    for k in range(3):
        lam[k] = max(lam[k], 1e-6)
        s += lam[k]
    px = 0.0
    py = 0.0
    for k in range(3):
        px += lam[k] / s * points[cells[c, k], 0]
        py += lam[k] / s * points[cells[c, k], 1]
    return px, py


@njit(cache=True, inline="always")
def _interp(f, cells, c, lam, out):
    for a in range(2):
        out[a] = (lam[0] * f[cells[c, 0], a] + lam[1] * f[cells[c, 1], a]
                  + lam[2] * f[cells[c, 2], a])


@njit(cache=True)
def substeps(x, cell, V, dt, courant, max_sub, points, cells, bary, h, nsub, dts):
    """Sub-steps per particle from its local Courant number |V| dt / h."""
    lam = np.empty(3)
    u = np.empty(2)
    for p in range(len(cell)):
        c = cell[p]
        _lam(bary, c, x[p, 0], x[p, 1], lam)
        _interp(V, cells, c, lam, u)
        cfl = np.sqrt(u[0] ** 2 + u[1] ** 2) * dt / h[c]
        n = int(np.ceil(cfl / courant))
        n = min(max(n, 1), max_sub)
        nsub[p] = n
        dts[p] = dt / n


@njit(cache=True)
def advect(x, v, cell, nsub, dts, status, V, A, points, cells, bary, nbr, edge_kind, n_own_cells):
    """X-IVAS (paper eq. 2.7): move along the streamlines of V^n and integrate the nodal
    acceleration A^n = (g - Pi)^n / rho + b along the same path, with midpoint sub-steps.

    Works on particles with status ACTIVE or UNLOCATED; leaves each DONE (in an owned cell),
    MIGRATE (in a ghost cell: the owner continues from the same state), UNLOCATED (its new
    position lies beyond this rank's cells: the owner of `cell` finishes the location) or OUTFLOW.
    Returns the number of sub-steps taken and of halo overruns (a midpoint beyond the ghost layer,
    integrated with an Euler sub-step instead).
    """
    lam = np.empty(3)
    u = np.empty(2)
    a = np.empty(2)
    taken = 0
    overruns = 0
    for p in range(len(cell)):
        st = status[p]
        if st != ACTIVE and st != UNLOCATED:
            continue
        c = cell[p]
        px, py = x[p, 0], x[p, 1]
        if st == UNLOCATED:
            r, cn = walk(c, px, py, bary, nbr, edge_kind, lam)
            if r == HIT_OPEN:
                status[p] = OUTFLOW
                continue
            if r == HIT_HALO:
                cell[p] = cn
                continue
            if r == HIT_WALL:
                px, py = _clamp(bary, points, cells, cn, px, py, lam)
                _lam(bary, cn, px, py, lam)
                _interp(V, cells, cn, lam, u)
                v[p, 0] = u[0]
                v[p, 1] = u[1]
            c = cn
            st = ACTIVE
        while nsub[p] > 0:
            hs = dts[p]
            _lam(bary, c, px, py, lam)
            _interp(V, cells, c, lam, u)
            mx = px + 0.5 * hs * u[0]
            my = py + 0.5 * hs * u[1]
            r, cm = walk(c, mx, my, bary, nbr, edge_kind, lam)
            if r == HIT_HALO:
                if c >= n_own_cells:
                    st = MIGRATE
                    break
                overruns += 1
                mx, my, cm = px, py, c
            elif r != FOUND:
                mx, my = _clamp(bary, points, cells, cm, mx, my, lam)
            _lam(bary, cm, mx, my, lam)
            _interp(V, cells, cm, lam, u)
            _interp(A, cells, cm, lam, a)
            nx = px + hs * u[0]
            ny = py + hs * u[1]
            r, cn = walk(c, nx, ny, bary, nbr, edge_kind, lam)
            if r == HIT_HALO and c >= n_own_cells:
                st = MIGRATE
                break
            v[p, 0] += hs * a[0]
            v[p, 1] += hs * a[1]
            nsub[p] -= 1
            taken += 1
            if r == HIT_OPEN:
                st = OUTFLOW
                px, py = nx, ny
                break
            if r == HIT_HALO:
                st = UNLOCATED
                px, py, c = nx, ny, cn
                break
            if r == HIT_WALL:
                # the discrete V^n is tangent to walls only at nodes: a particle pushed into a
                # wall is held at the wall and takes the local velocity, so it cannot carry
                # momentum into the wall (which the projection would turn into spurious forcing)
                nx, ny = _clamp(bary, points, cells, cn, nx, ny, lam)
                _lam(bary, cn, nx, ny, lam)
                _interp(V, cells, cn, lam, u)
                v[p, 0] = u[0]
                v[p, 1] = u[1]
            px, py, c = nx, ny, cn
        if st == ACTIVE:
            st = DONE if c < n_own_cells else MIGRATE
        status[p] = st
        cell[p] = c
        x[p, 0] = px
        x[p, 1] = py
    return taken, overruns


@njit(cache=True)
def subelement(x, cell, bary):
    """Sub-element (0, 1, 2: the vertex with the largest barycentric coordinate) of each particle."""
    lam = np.empty(3)
    out = np.empty(len(cell), dtype=np.int64)
    for p in range(len(cell)):
        _lam(bary, cell[p], x[p, 0], x[p, 1], lam)
        k = 0
        if lam[1] > lam[k]:
            k = 1
        if lam[2] > lam[k]:
            k = 2
        out[p] = k
    return out


@njit(cache=True)
def interpolate(f, x, cell, cells, bary, out):
    """out[p] = P1 interpolation of the nodal field f (nl, 2) at particle p."""
    lam = np.empty(3)
    u = np.empty(2)
    for p in range(len(cell)):
        _lam(bary, cell[p], x[p, 0], x[p, 1], lam)
        _interp(f, cells, cell[p], lam, u)
        out[p, 0] = u[0]
        out[p, 1] = u[1]


# ---------------------------------------------------------------------------- seeding
def seed(mesh, counts_needed, step, first_pattern, V):
    """New particles: counts_needed (n_own_cells, 3) per owned sub-element, pattern points
    first_pattern[c, s], first_pattern + 1, ...; velocity interpolated from the nodal field V."""
    c, s = np.nonzero(counts_needed)
    n = counts_needed[c, s]
    c, s = np.repeat(c, n), np.repeat(s, n)
    start = np.repeat(np.cumsum(n) - n, n)
    j = first_pattern[c, s] + np.arange(len(c)) - start
    lam = np.empty((len(c), 3))
    for k in range(3):  # pattern point of sub-element s, rotated so that it favours vertex s
        lam[np.arange(len(c)), (s + k) % 3] = PATTERN[j, k]
    xy = np.einsum("pk,pkd->pd", lam, mesh.points[mesh.cells[c]])
    pid = ((np.int64(step) * 3 * mesh.n_cells + 3 * mesh.cell_gid[c] + s) * 3 + j).astype(np.int64)
    p = Particles(len(c), x=xy, pid=pid, cell=c)
    interpolate(V, p.x, p.cell, mesh.cells, mesh.bary, p.v)
    p.status[:] = DONE
    return p


def reseed(mesh, parts, pmin, pmax, step, V):
    """Keep between pmin and pmax particles in every owned sub-element.

    Empty-ish sub-elements get new particles (velocity from the nodal field V); over-full ones
    lose the particles with the largest ids.  Returns (number added, number deleted).
    """
    nco = mesh.n_own_cells
    sub = subelement(parts.x, parts.cell, mesh.bary)
    key = parts.cell * 3 + sub
    count = np.bincount(key, minlength=3 * nco).reshape(nco, 3)
    deleted = 0
    over = count > pmax
    if over.any():
        sel = np.flatnonzero(over.ravel()[key])
        order = sel[np.lexsort((-parts.pid[sel], key[sel]))]
        # within each over-full sub-element drop the first (count - pmax) of the id-descending order
        k = key[order]
        first = np.r_[0, np.flatnonzero(np.diff(k)) + 1]
        rank_in = np.arange(len(order)) - np.repeat(first, np.diff(np.r_[first, len(order)]))
        drop = order[rank_in < (count.ravel()[k] - pmax)]
        mask = np.ones(len(parts), dtype=bool)
        mask[drop] = False
        parts.keep(mask)
        deleted = len(drop)
        count = np.minimum(count, pmax)
    need = np.maximum(pmin - count, 0)
    added = 0
    if need.any():
        new = seed(mesh, need, step, np.minimum(count, 3 - need), V)
        parts.extend(new)
        added = len(new)
    return added, deleted


def initial_particles(mesh, per_sub, V):
    need = np.full((mesh.n_own_cells, 3), per_sub, dtype=np.int64)
    return seed(mesh, need, 0, np.zeros_like(need), V)
