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
    """Structure of arrays: x, v (n, 2); pid, cell (local), nsub, dts, status (n,).

    The attributes are views of length n into buffers that may be longer, so that removing
    particles (in place, order kept) and appending a few do not allocate and copy the whole set.
    """

    def __init__(self, n=0, **arrays):
        self._buf = {}
        for k, (dt, w) in FIELDS.items():
            shape = (n, w) if w else (n,)
            # buffers own their memory (a view of the caller's array would be compacted in place)
            self._buf[k] = (np.array(arrays[k], dtype=dt, order="C", copy=True) if k in arrays
                            else np.zeros(shape, dtype=dt))
        self._set_views(n)

    def _set_views(self, n):
        for k in FIELDS:
            setattr(self, k, self._buf[k][:n])

    def _sync(self):
        """Adopt an attribute that was replaced by assignment (parts.x = ...) as its buffer."""
        for k in FIELDS:
            a = getattr(self, k)
            if a.base is not self._buf[k] and a is not self._buf[k]:
                self._buf[k] = np.ascontiguousarray(a, dtype=FIELDS[k][0])

    def __len__(self):
        return len(self.pid)

    def keep(self, mask):
        """Keep the particles where the boolean mask is True (in place, in order), or take the
        particles at the indices `mask` in that order."""
        self._sync()
        mask = np.asarray(mask)
        if mask.dtype == np.bool_:
            n = len(self)
            m = n
            for k in FIELDS:
                a = self._buf[k]
                m = _compact(mask, a.reshape(a.shape[0], -1), n)
            self._set_views(m)
        else:
            for k in FIELDS:
                self._buf[k] = np.ascontiguousarray(getattr(self, k)[mask])
            self._set_views(len(mask))

    def extend(self, other):
        self._sync()
        n, m = len(self), len(other)
        if n + m > len(self._buf["pid"]):
            cap = max(n + m, int(1.25 * (n + m)) + 64)
            for k, (dt, w) in FIELDS.items():
                new = np.empty((cap, w) if w else (cap,), dtype=dt)
                new[:n] = self._buf[k][:n]
                self._buf[k] = new
        for k in FIELDS:
            self._buf[k][n:n + m] = getattr(other, k)
        self._set_views(n + m)

    def replace(self, mask, other):
        """Keep the particles where mask is True and append `other`."""
        self.keep(mask)
        self.extend(other)

    def sort(self):
        """Order by cell, then id (memory locality for the kernels)."""
        self.keep(np.lexsort((self.pid, self.cell)))


@njit(cache=True)
def _compact(mask, a, n):
    """Move the rows i < n of a (2D) with mask[i] to the front, in order; returns their count."""
    m = 0
    for i in range(n):
        if mask[i]:
            if m != i:
                for j in range(a.shape[1]):
                    a[m, j] = a[i, j]
            m += 1
    return m


# ----------------------------------------------------------------------------- numba kernels
@njit(cache=True, inline="always")
def _lam(bary, c, x, y):
    """Barycentric coordinates of (x, y) in cell c."""
    return (bary[c, 0, 0] + bary[c, 0, 1] * x + bary[c, 0, 2] * y,
            bary[c, 1, 0] + bary[c, 1, 1] * x + bary[c, 1, 2] * y,
            bary[c, 2, 0] + bary[c, 2, 1] * x + bary[c, 2, 2] * y)


@njit(cache=True, inline="always")
def _interp(f, cells, c, l0, l1, l2):
    """P1 interpolation of the nodal field f (n, 2) in cell c."""
    i, j, k = cells[c, 0], cells[c, 1], cells[c, 2]
    return (l0 * f[i, 0] + l1 * f[j, 0] + l2 * f[k, 0],
            l0 * f[i, 1] + l1 * f[j, 1] + l2 * f[k, 1])


@njit(cache=True, inline="always")
def walk(c, x, y, bary, nbr, edge_kind):
    """Walk from cell c towards (x, y) across the edge of most negative barycentric coordinate.

    Returns (result, cell, l0, l1, l2): FOUND with the containing cell and the coordinates there;
    HIT_WALL / HIT_OPEN and the last cell when the point lies beyond a wall / open boundary
    edge; HIT_HALO and the last local cell when the walk leaves this rank's cells.
    """
    for _ in range(MAX_WALK):
        l0, l1, l2 = _lam(bary, c, x, y)
        k = 0
        m = l0
        if l1 < m:
            k, m = 1, l1
        if l2 < m:
            k, m = 2, l2
        if m >= -1e-12:
            return FOUND, c, l0, l1, l2
        nb = nbr[c, k]
        if nb == -1:
            # a boundary edge; next to a re-entrant corner the point may still lie beyond
            # another negative edge that has a neighbour: walk there instead
            best = 0.0
            for j in range(3):
                lj = l0 if j == 0 else (l1 if j == 1 else l2)
                if j != k and lj < -1e-12 and nbr[c, j] != -1 and lj < best:
                    best, k = lj, j
            nb = nbr[c, k]
        if nb >= 0:
            c = nb
        elif nb == -1:
            return (HIT_OPEN if edge_kind[c, k] == 1 else HIT_WALL), c, l0, l1, l2
        else:
            return HIT_HALO, c, l0, l1, l2
    l0, l1, l2 = _lam(bary, c, x, y)
    return HIT_WALL, c, l0, l1, l2


@njit(cache=True, inline="always")
def _clamp(points, cells, c, l0, l1, l2):
    """The point of cell c with coordinates clipped to >= 1e-6 and renormalised (a point beyond
    a wall is brought back just inside); returns (x, y, l0, l1, l2)."""
    l0, l1, l2 = max(l0, 1e-6), max(l1, 1e-6), max(l2, 1e-6)
    s = l0 + l1 + l2
    l0, l1, l2 = l0 / s, l1 / s, l2 / s
    i, j, k = cells[c, 0], cells[c, 1], cells[c, 2]
    return (l0 * points[i, 0] + l1 * points[j, 0] + l2 * points[k, 0],
            l0 * points[i, 1] + l1 * points[j, 1] + l2 * points[k, 1], l0, l1, l2)


@njit(cache=True)
def substeps(x, cell, V, dt, courant, max_sub, points, cells, bary, h, nsub, dts):
    """Sub-steps per particle from its local Courant number |V| dt / h."""
    for p in range(len(cell)):
        c = cell[p]
        l0, l1, l2 = _lam(bary, c, x[p, 0], x[p, 1])
        ux, uy = _interp(V, cells, c, l0, l1, l2)
        cfl = np.sqrt(ux * ux + uy * uy) * dt / h[c]
        n = int(np.ceil(cfl / courant))
        n = min(max(n, 1), max_sub)
        nsub[p] = n
        dts[p] = dt / n


@njit(cache=True, fastmath=True)
def advect(x, v, cell, nsub, dts, status, V, A, points, cells, bary, nbr, edge_kind, n_own_cells):
    """X-IVAS (paper eq. 2.7): move along the streamlines of V and integrate the nodal
    acceleration A = (g - Pi) / rho along the same path, with midpoint sub-steps (V, A: the
    step-n fields, or their extrapolation to t^{n+1/2}: see solver.py).

    Works on particles with status ACTIVE or UNLOCATED; leaves each DONE (in an owned cell),
    MIGRATE (in a ghost cell: the owner continues from the same state), UNLOCATED (its new
    position lies beyond this rank's cells: the owner of `cell` finishes the location) or OUTFLOW.
    A particle pushed into a wall is held just inside it and takes the local velocity: the
    discrete V^n is tangent to walls only at the nodes, and momentum carried into a wall would
    come back through the projection as a spurious force.
    Returns the number of sub-steps taken and of halo overruns (a midpoint beyond the ghost layer,
    integrated with an Euler sub-step instead).
    """
    taken = 0
    overruns = 0
    for p in range(len(cell)):
        st = status[p]
        if st != ACTIVE and st != UNLOCATED:
            continue
        c = cell[p]
        px, py = x[p, 0], x[p, 1]
        vx, vy = v[p, 0], v[p, 1]
        if st == UNLOCATED:
            r, c, l0, l1, l2 = walk(c, px, py, bary, nbr, edge_kind)
            if r == HIT_OPEN:
                status[p] = OUTFLOW
                continue
            if r == HIT_HALO:
                cell[p] = c
                continue
            if r == HIT_WALL:
                px, py, l0, l1, l2 = _clamp(points, cells, c, l0, l1, l2)
                vx, vy = _interp(V, cells, c, l0, l1, l2)
            st = ACTIVE
        else:
            l0, l1, l2 = _lam(bary, c, px, py)
        n_left = nsub[p]
        hs = dts[p]
        while n_left > 0:
            # (l0, l1, l2) are the coordinates of (px, py) in c
            ux, uy = _interp(V, cells, c, l0, l1, l2)
            mx = px + 0.5 * hs * ux
            my = py + 0.5 * hs * uy
            r, cm, m0, m1, m2 = walk(c, mx, my, bary, nbr, edge_kind)
            if r == HIT_HALO:
                if c >= n_own_cells:
                    st = MIGRATE
                    break
                overruns += 1
                cm, m0, m1, m2 = c, l0, l1, l2
            elif r != FOUND:
                mx, my, m0, m1, m2 = _clamp(points, cells, cm, m0, m1, m2)
            ux, uy = _interp(V, cells, cm, m0, m1, m2)
            ax, ay = _interp(A, cells, cm, m0, m1, m2)
            nx = px + hs * ux
            ny = py + hs * uy
            r, cn, n0, n1, n2 = walk(c, nx, ny, bary, nbr, edge_kind)
            if r == HIT_HALO and c >= n_own_cells:
                st = MIGRATE
                break
            vx += hs * ax
            vy += hs * ay
            n_left -= 1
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
                nx, ny, n0, n1, n2 = _clamp(points, cells, cn, n0, n1, n2)
                vx, vy = _interp(V, cells, cn, n0, n1, n2)
            px, py, c = nx, ny, cn
            l0, l1, l2 = n0, n1, n2
        if st == ACTIVE:
            st = DONE if c < n_own_cells else MIGRATE
        status[p] = st
        cell[p] = c
        nsub[p] = n_left
        x[p, 0] = px
        x[p, 1] = py
        v[p, 0] = vx
        v[p, 1] = vy
    return taken, overruns


@njit(cache=True)
def subelement(x, cell, bary):
    """Sub-element (0, 1, 2: the vertex with the largest barycentric coordinate) of each particle."""
    out = np.empty(len(cell), dtype=np.int64)
    for p in range(len(cell)):
        l0, l1, l2 = _lam(bary, cell[p], x[p, 0], x[p, 1])
        k = 0
        if l1 > l0:
            k = 1
        if l2 > max(l0, l1):
            k = 2
        out[p] = k
    return out


@njit(cache=True)
def audit(x, cell, bary, n_own_cells, tol):
    """Invariants of the particle set after a step: every particle sits in an owned cell and
    inside it (barycentric coordinates >= -tol), and the count per sub-element.  Returns
    (index of the first bad particle or -1, counts (n_own_cells, 3))."""
    counts = np.zeros((n_own_cells, 3), dtype=np.int64)
    bad = -1
    for p in range(len(cell)):
        c = cell[p]
        if c < 0 or c >= n_own_cells:
            if bad < 0:
                bad = p
            continue
        l0, l1, l2 = _lam(bary, c, x[p, 0], x[p, 1])
        if min(l0, min(l1, l2)) < -tol and bad < 0:
            bad = p
        k = 0
        if l1 > l0:
            k = 1
        if l2 > max(l0, l1):
            k = 2
        counts[c, k] += 1
    return bad, counts


@njit(cache=True)
def interpolate(f, x, cell, cells, bary, out):
    """out[p] = P1 interpolation of the nodal field f (nl, 2) at particle p."""
    for p in range(len(cell)):
        l0, l1, l2 = _lam(bary, cell[p], x[p, 0], x[p, 1])
        out[p, 0], out[p, 1] = _interp(f, cells, cell[p], l0, l1, l2)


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
    mask = np.ones(len(parts), dtype=bool)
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
        mask[drop] = False
        deleted = len(drop)
        count = np.minimum(count, pmax)
    need = np.maximum(pmin - count, 0)
    new = seed(mesh, need, step, np.minimum(count, 3 - need), V) if need.any() else Particles()
    if deleted or len(new):
        parts.replace(mask, new)        # one copy of the particle arrays
    return len(new), deleted


def initial_particles(mesh, per_sub, V):
    need = np.full((mesh.n_own_cells, 3), per_sub, dtype=np.int64)
    return seed(mesh, need, 0, np.zeros_like(need), V)


@njit(cache=True, inline="always")
def _locate_inside(c, x, y, points, cells, bary, nbr, edge_kind):
    """Locate (x, y) from cell c, clamping it inside the domain at a boundary; ok is False when
    the point lies beyond this rank's cells."""
    r, c, l0, l1, l2 = walk(c, x, y, bary, nbr, edge_kind)
    if r == HIT_HALO:
        return False, x, y, c, l0, l1, l2
    if r != FOUND:
        x, y, l0, l1, l2 = _clamp(points, cells, c, l0, l1, l2)
    return True, x, y, c, l0, l1, l2


@njit(cache=True)
def backtrack(nodes, node_cell, V, A, dt, courant, max_sub, points, cells, bary, nbr, edge_kind,
              node_h, out):
    """Semi-Lagrangian value for nodes that no particle reached: follow the streamline of V
    backwards from the node for dt (midpoint sub-steps) and set out[i] = V(x_d) - V(x_i) plus
    the acceleration integrated along the path, i.e. the increment a particle arriving at the node
    would have brought.  Returns the number of nodes whose path left this rank's cells (those
    keep the value already in out)."""
    failed = 0
    for q in range(len(nodes)):
        i = nodes[q]
        c = node_cell[i]
        px, py = points[i, 0], points[i, 1]
        l0, l1, l2 = _lam(bary, c, px, py)
        u0x, u0y = _interp(V, cells, c, l0, l1, l2)
        n = int(np.ceil(np.sqrt(u0x * u0x + u0y * u0y) * dt / (courant * node_h[i])))
        n = min(max(n, 1), max_sub)
        hs = dt / n
        gx, gy = 0.0, 0.0
        ok = True
        for _ in range(n):
            ux, uy = _interp(V, cells, c, l0, l1, l2)
            ok, mx, my, cm, m0, m1, m2 = _locate_inside(c, px - 0.5 * hs * ux, py - 0.5 * hs * uy,
                                                        points, cells, bary, nbr, edge_kind)
            if not ok:
                break
            ux, uy = _interp(V, cells, cm, m0, m1, m2)
            ax, ay = _interp(A, cells, cm, m0, m1, m2)
            gx += hs * ax
            gy += hs * ay
            ok, px, py, c, l0, l1, l2 = _locate_inside(c, px - hs * ux, py - hs * uy, points, cells,
                                                       bary, nbr, edge_kind)
            if not ok:
                break
        if not ok:
            failed += 1
            continue
        vx, vy = _interp(V, cells, c, l0, l1, l2)
        out[i, 0] = vx + gx - u0x
        out[i, 1] = vy + gy - u0y
    return failed
