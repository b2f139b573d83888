"""Particles: structure-of-arrays storage, location by neighbour walking, X-IVAS streamline
integration, seeding and reseeding per sub-element.  Hot loops are numba kernels.

One code path for triangles (d = 2) and tetrahedra (d = 3): the dimension is that of the arrays
(x (n, d), cells (nc, d + 1), bary (nc, d + 1, d + 1), nbr (nc, d + 1)); the kernels loop over
the d + 1 vertices / faces of a cell, with scratch arrays allocated once per kernel call.

Sub-elements (the paper's section 4.1): each simplex is split into d + 1 regions, one around
each vertex (a triangle: bounded by the two half edges at the vertex and the centroid).  A point
lies in the sub-element of vertex k exactly when its barycentric coordinate lambda_k is the
largest (the first such k on a tie).

Particle ids are global and rank-count independent: the particle seeded at step n in
sub-element s of mesh cell c at pattern point j has id ((n (d + 1) Nc) + (d + 1) c + s) NPAT + j,
NPAT the number of pattern points per sub-element (3 in 2D, 4 in 3D).
"""
from typing import NamedTuple, Optional

import numpy as np
from numba import njit

from .config import MAX_SUBSTEPS

# particle status during streamline integration and migration (GONE: sent to another rank,
# removed after the last migration round)
ACTIVE, DONE, MIGRATE, UNLOCATED, OUTFLOW, GONE = 0, 1, 2, 3, 4, 5
# results of a walk
FOUND, HIT_WALL, HIT_OPEN, HIT_HALO = 0, 1, 2, 3
MAX_WALK = 500

# barycentric points used for seeding sub-element s, rotated so that column k is the coordinate
# of vertex (s + k) mod (d + 1): column 0 (lambda_s) is the largest, so every point lies inside
# the sub-element of s.
# 2D: one point on the median through s, two beside it towards either other vertex.
# 3D: one point on the median through s (lambda_s = 0.55; the sub-element's centroid has 25/48),
#     three beside it, each leaning towards one other vertex (lambda_s = 0.40 > 0.30 > 0.15).
PATTERNS = {2: np.array([[2 / 3, 1 / 6, 1 / 6], [0.45, 0.40, 0.15], [0.45, 0.15, 0.40]]),
            3: np.array([[0.55, 0.15, 0.15, 0.15], [0.40, 0.30, 0.15, 0.15],
                         [0.40, 0.15, 0.30, 0.15], [0.40, 0.15, 0.15, 0.30]])}
PATTERN = PATTERNS[2]

# numba compiles a helper that another kernel calls with the caller's fastmath unless the
# helper sets it (numba.core.cpu: flags.inherit_if_not_set("fastmath")), once per signature:
# whichever kernel compiled it first in a process decided for every later one, and the numba
# cache kept that.  So every numba function of the package says which it is (fastmath= or
# inline="always", which takes the caller's flags; tests/test_particles.py checks every
# module): the streamline kernels and their own _affine fastmath, everything else strict.
# Shared with the strict kernels, _lam, _interp, _walk and _clamp are strict: as the start-up
# warm-up's order made them before 2026-12-22 in 2D, and _lam / _interp in 3D; in 3D the
# streamline kernel had a fastmath _walk (comparisons only: the same results) and _clamp (a
# particle brought back inside a wall: now strict, ulps).

VEC = -1   # FIELDS width of the (n, d) fields
# 8-byte positions, velocities and global ids (ids reach step x cells x 12); the local cell in
# 32 bits, the sub-steps left and of the whole step (whose length is dt / ntot) in 16
# (config: max_substeps <= MAX_SUBSTEPS), the status in 8: 49 bytes a particle in 2D, 65 in 3D
# (72 and 88 with every field in 8 bytes)
FIELDS = {"x": (np.float64, VEC), "v": (np.float64, VEC), "pid": (np.int64, 0),
          "cell": (np.int32, 0), "nsub": (np.int16, 0), "ntot": (np.int16, 0),
          "status": (np.int8, 0)}
# the fields a checkpoint stores (checkpoint.write; the cell as its mesh id): nsub, ntot and
# status are set again by every step.  The last good step's copy (State.snapshot) keeps the same.
CHECKPOINT_FIELDS = ("x", "v", "pid", "cell")


class Particles:
    """Structure of arrays: x, v (n, d); pid, cell (local), nsub, ntot, status (n,) (FIELDS).

    The dimension d is `dim`, or else the width of the x (or v) given, or else 2.
    The attributes are views of length n into buffers that may be longer, so that removing
    particles (in place, order kept) and appending a few do not allocate and copy the whole set.
    """

    def __init__(self, n=0, *, dim=None, **arrays):
        if dim is None:
            given = [np.shape(arrays[k]) for k in ("x", "v") if k in arrays]
            dim = given[0][1] if given and len(given[0]) == 2 else 2
        self.dim = int(dim)
        self._buf = {}
        for k, (dt, w) in FIELDS.items():
            # buffers own their memory (a view of the caller's array would be compacted in place)
            self._buf[k] = (np.array(arrays[k], dtype=dt, order="C", copy=True) if k in arrays
                            else np.zeros(self._shape(k, n), dtype=dt))
        self._set_views(n)

    def _shape(self, k, n):
        w = FIELDS[k][1]
        return (n, self.dim) if w == VEC else ((n, w) if w else (n,))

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
            if len(mask) != n:
                raise ValueError(f"keep: a mask of {len(mask)} for {n} particles")
            runs = _kept_runs(mask, n)
            m = int(runs[:, 1].sum())
            for k in FIELDS:
                a = self._buf[k]
                _move_runs(a.reshape(-1), int(np.prod(a.shape[1:])), runs)
            self._set_views(m)
        else:       # gathered column by column: one column's scratch copy at a time
            old, n = len(self), len(mask)
            order = mask.astype(np.int64, copy=False)
            if n and (order.min() < 0 or order.max() >= old):
                raise IndexError(f"particle index out of range 0 .. {old - 1}")
            for k in FIELDS:
                a = self._buf[k]
                if n > len(a):          # a longer set than the buffer holds: a new buffer
                    self._buf[k] = np.empty(self._shape(k, n), dtype=a.dtype)
                gather_rows(a[:old], order, self._buf[k][:n])
                setattr(self, k, self._buf[k][:n])     # (the old buffer goes now)
                del a

    def extend(self, other):
        self._sync()
        n, m = len(self), len(other)
        if m == 0:
            return
        if other.dim != self.dim:
            raise ValueError(f"cannot extend {self.dim}D particles with {other.dim}D ones")
        if n + m > min(len(b) for b in self._buf.values()):
            self.reserve(n + m)
        for k in FIELDS:
            self._buf[k][n:n + m] = getattr(other, k)
        self._set_views(n + m)

    def reserve(self, n):
        """Buffers for at least n particles, with 25% room to grow beyond (regrown one field at a
        time: the old buffer goes as soon as it is copied)."""
        cap = max(n, int(1.25 * n) + 64)
        m = len(self)
        for k, (dt, w) in FIELDS.items():
            if len(self._buf[k]) < n:
                new = np.empty(self._shape(k, cap), dtype=dt)
                new[:m] = self._buf[k][:m]
                self._buf[k] = new
                setattr(self, k, new[:m])

    def replace(self, mask, other):
        """Keep the particles where mask is True and append `other`."""
        self.keep(mask)
        self.extend(other)

    def sort(self):
        """Order by cell, then id (memory locality for the kernels; the order of np.lexsort((pid,
        cell)), by a counting sort over the cells: about 2 against 32 ms for 300k particles)."""
        if len(self) and self.cell.min() < 0:
            raise ValueError("sort: a particle without a cell (negative cell index)")
        self.keep(_cell_id_order(self.cell, self.pid, int(self.cell.max()) + 1 if len(self) else 0))


def gather_rows(src, order, dst):
    """dst[i] = src[order[i]] for the rows i < len(order), a column at a time through one
    contiguous scratch column, not a copy of the array: dst may be src itself (a permutation in
    place when order is one).  order: int64 indices, checked by the caller."""
    w = int(np.prod(src.shape[1:], dtype=np.int64))
    s2, d2 = src.reshape(len(src), w), dst.reshape(len(dst), w)
    out = np.empty(len(order), dtype=src.dtype)
    for j in range(w):
        _gather_column(s2, j, order, out)
        d2[:len(order), j] = out
    return dst


@njit(cache=True, fastmath=False)
def _gather_column(a, j, order, out):
    """out[i] = a[order[i], j]."""
    for i in range(len(order)):
        out[i] = a[order[i], j]


@njit(cache=True, fastmath=False)
def _cell_id_order(cell, pid, nc):
    """The permutation sorting the particles by cell (0 .. nc - 1), then id: a counting sort over
    the cells (stable), then each cell's few particles by id (insertion sort)."""
    start = np.zeros(nc + 1, dtype=np.int64)
    for p in range(len(cell)):
        start[cell[p] + 1] += 1
    for c in range(nc):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    order = np.empty(len(cell), dtype=np.int64)
    for p in range(len(cell)):
        c = cell[p]
        order[fill[c]] = p
        fill[c] += 1
    for c in range(nc):
        for i in range(start[c] + 1, start[c + 1]):
            q = order[i]
            j = i - 1
            while j >= start[c] and pid[order[j]] > pid[q]:
                order[j + 1] = order[j]
                j -= 1
            order[j + 1] = q
    return order


@njit(cache=True, fastmath=False)
def _kept_runs(mask, n):
    """The runs of consecutive True in mask[:n] as (start, length) rows, in order; a run that
    starts at 0 stays where it is and gets start -1 (its length still counts)."""
    count = 0
    for i in range(n):
        if mask[i] and (i == 0 or not mask[i - 1]):
            count += 1
    runs = np.empty((count, 2), dtype=np.int64)
    r = 0
    i = 0
    while i < n:
        if mask[i]:
            j = i
            while j < n and mask[j]:
                j += 1
            runs[r, 0] = i if i > 0 else -1
            runs[r, 1] = j - i
            r += 1
            i = j
        else:
            i += 1
    return runs


@njit(cache=True, fastmath=False)
def _move_runs(flat, w, runs):
    """Move the kept runs of rows (width w, flat storage) to the front, in order, in place (no
    scratch copy: numba copies an overlapping slice before assigning it, which for a long run
    was a transient the size of the field)."""
    m = 0
    for r in range(runs.shape[0]):
        s, ln = runs[r, 0], runs[r, 1]
        if s >= 0 and s != m:
            src, dst, ln_w = s * w, m * w, ln * w
            gap = src - dst
            if gap >= 64:   # slices that do not overlap (an overlapping one is copied first)
                q = 0
                while q < ln_w:
                    e = min(q + gap, ln_w)
                    flat[dst + q:dst + e] = flat[src + q:src + e]
                    q = e
            else:
                for q in range(ln_w):
                    flat[dst + q] = flat[src + q]
        m += ln


# ----------------------------------------------------------------------------- numba kernels
# The kernels take the dimension as their last argument D = DIM[d], a tuple of length d: numba
# compiles (and caches) one machine code per dimension with d = len(D) a constant, so the loops
# over the d + 1 vertices and the d coordinates are unrolled (about 2-5 times faster than with
# d read from an array shape).  The public functions below (substeps, advect, ...) add D.
DIM = {2: (0, 0), 3: (0, 0, 0)}


def _dim(a):
    """D for the (n, d) array a."""
    return DIM[a.shape[1]]


# Helpers on one point: xp (d,) its coordinates, lam (d + 1,) its barycentric coordinates in a
# cell.  Sums are accumulated in the order of the vertices, starting from the first term (the
# 2D arithmetic of the unrolled kernels, bit for bit).  Not inline="always": numba's IR inlining
# of array arguments costs reference counting in the hot loops (2x slower); LLVM inlines them.

@njit(cache=True, fastmath=False)
def _lam(bary, c, xp, lam, D):
    """lam = barycentric coordinates of the point xp in cell c."""
    for k in range(len(D) + 1):
        s = bary[c, k, 0]
        for a in range(len(D)):
            s += bary[c, k, 1 + a] * xp[a]
        lam[k] = s


@njit(cache=True, fastmath=False)
def _interp(f, cells, c, lam, out, D):
    """out = P1 interpolation of the nodal field f (n, d) in cell c at coordinates lam."""
    for a in range(len(D)):
        s = lam[0] * f[cells[c, 0], a]
        for k in range(1, len(D) + 1):
            s += lam[k] * f[cells[c, k], a]
        out[a] = s


@njit(cache=True, fastmath=True)
def _affine(C, c, o, xp, out, D):
    """out = the fields o .. o + d - 1 of the per-cell affine forms C (see cell_forms) at xp."""
    for a in range(len(D)):
        s = C[c, o + a, 0]
        for t in range(len(D)):
            s += C[c, o + a, 1 + t] * xp[t]
        out[a] = s


@njit(cache=True, fastmath=False)
def _cell_forms(F, cells, bary, C, D):
    for c in range(len(cells)):
        for a in range(F.shape[1]):
            for t in range(len(D) + 1):
                s = bary[c, 0, t] * F[cells[c, 0], a]
                for k in range(1, len(D) + 1):
                    s += bary[c, k, t] * F[cells[c, k], a]
                C[c, a, t] = s


def cell_forms(F, cells, bary):
    """The P1 field F (n, m) of every cell as an affine form: C (nc, m, d + 1) with
    F_a(x) = C[c, a, 0] + sum_t C[c, a, 1 + t] x_t in cell c (lambda_k = bary[c, k] . (1, x), so
    C[c, a, t] = sum_k bary[c, k, t] F[cells[c, k], a]).  The streamline kernels evaluate V and A
    from it: one contiguous row per cell and no barycentric step between a position and its
    velocity, which shortens each sub-step's chain of dependent operations (jobs/
    bench_streamlines.py, back to back: 25.6-27.2 -> 33.0 M sub-steps/s in 2D; 3D 5.96 -> 6.69 M)."""
    d = cells.shape[1] - 1
    C = np.empty((len(cells), F.shape[1], d + 1))
    _cell_forms(np.ascontiguousarray(F, dtype=np.float64), cells, bary, C, DIM[d])
    return C


@njit(cache=True, fastmath=False)
def _argmax(lam, D):
    """The sub-element: the first k of largest lam[k]."""
    k = 0
    for j in range(1, len(D) + 1):
        if lam[j] > lam[k]:
            k = j
    return k


@njit(cache=True, fastmath=False)
def _walk(c, xp, bary, nbr, edge_kind, lam, D):
    """Walk from cell c towards the point xp across the face of most negative barycentric
    coordinate; lam gets the coordinates of xp in the cell returned.

    Returns (result, cell): FOUND with the containing cell; HIT_WALL / HIT_OPEN and the last cell
    when the point lies beyond a wall / open boundary face; HIT_HALO and the last local cell
    when the walk leaves this rank's cells.
    """
    nf = len(D) + 1
    for _ in range(MAX_WALK):
        _lam(bary, c, xp, lam, D)
        k = 0
        m = lam[0]
        for j in range(1, nf):
            if lam[j] < m:
                k, m = j, lam[j]
        if m >= -1e-12:
            return FOUND, c
        nb = nbr[c, k]
        if nb == -1:
            # a boundary face; next to a re-entrant corner / edge the point may still lie beyond
            # another negative face that has a neighbour: walk there instead
            best = 0.0
            for j in range(nf):
                lj = lam[j]
                if j != k and lj < -1e-12 and nbr[c, j] != -1 and lj < best:
                    best, k = lj, j
            nb = nbr[c, k]
        if nb >= 0:
            c = nb
        elif nb == -1:
            return (HIT_OPEN if edge_kind[c, k] == 1 else HIT_WALL), c
        else:
            return HIT_HALO, c
    _lam(bary, c, xp, lam, D)
    return HIT_WALL, c


@njit(cache=True, fastmath=False)
def _walk_point(c, xp, bary, nbr, edge_kind, D):
    lam = np.empty(len(D) + 1)
    r, c = _walk(c, xp, bary, nbr, edge_kind, lam, D)
    return r, c, lam


def walk(c, *args):
    """walk(c, x_0, ..., x_{d-1}, bary, nbr, edge_kind): locate the point x from cell c (see
    _walk).  Returns (result, cell, lambda_0, ..., lambda_d) (the kernels call _walk)."""
    *xs, bary, nbr, edge_kind = args
    r, c, lam = _walk_point(c, np.array(xs, dtype=np.float64), bary, nbr, edge_kind, DIM[len(xs)])
    return (int(r), int(c), *lam)


@njit(cache=True, fastmath=False)
def _clamp(points, cells, c, lam, xp, D):
    """The point of cell c with coordinates lam clipped to >= 1e-6 and renormalised (a point
    beyond a wall is brought back just inside): lam and xp get its coordinates."""
    s = 0.0
    for k in range(len(D) + 1):
        lam[k] = max(lam[k], 1e-6)
        s = lam[k] if k == 0 else s + lam[k]
    for k in range(len(D) + 1):
        lam[k] = lam[k] / s
    _interp(points, cells, c, lam, xp, D)


@njit(cache=True, fastmath=False)
def _substeps(x, cell, V, dt, courant, max_sub, points, cells, bary, h, nsub, ntot, v, kick,
              coef, D):
    """Sub-steps per particle from its local Courant number |V| dt / h; with kick (nl, d)
    non-empty also v -= coef kick(x_p) (the departure half of a trapezoidal rule: one pass over
    the particles for both)."""
    d = len(D)
    xp = np.empty(d)
    u = np.empty(d)
    g = np.empty(d)
    lam = np.empty(d + 1)
    kicked = kick.shape[0] > 0
    for p in range(len(cell)):
        c = cell[p]
        for a in range(d):
            xp[a] = x[p, a]
        _lam(bary, c, xp, lam, D)
        if kicked:
            _interp(kick, cells, c, lam, g, D)
            for a in range(d):
                v[p, a] -= coef * g[a]
        _interp(V, cells, c, lam, u, D)
        s = u[0] * u[0]
        for a in range(1, d):
            s += u[a] * u[a]
        cfl = np.sqrt(s) * dt / h[c]
        n = int(np.ceil(cfl / courant))
        n = min(max(n, 1), max_sub)
        nsub[p] = n
        ntot[p] = n


@njit(cache=True, fastmath=False)
def _substeps_tri(x, cell, V, dt, courant, max_sub, cells, bary, h, nsub, ntot, v, kick, coef):
    """_substeps unrolled for triangles, with the same operations in the same order (the same
    counts and velocities, bit for bit: tests/test_particles.py)."""
    kicked = kick.shape[0] > 0
    for p in range(len(cell)):
        c = cell[p]
        x0, x1 = x[p, 0], x[p, 1]
        l0 = bary[c, 0, 0] + bary[c, 0, 1] * x0 + bary[c, 0, 2] * x1
        l1 = bary[c, 1, 0] + bary[c, 1, 1] * x0 + bary[c, 1, 2] * x1
        l2 = bary[c, 2, 0] + bary[c, 2, 1] * x0 + bary[c, 2, 2] * x1
        i, j, k = cells[c, 0], cells[c, 1], cells[c, 2]
        if kicked:
            v[p, 0] -= coef * (l0 * kick[i, 0] + l1 * kick[j, 0] + l2 * kick[k, 0])
            v[p, 1] -= coef * (l0 * kick[i, 1] + l1 * kick[j, 1] + l2 * kick[k, 1])
        u0 = l0 * V[i, 0] + l1 * V[j, 0] + l2 * V[k, 0]
        u1 = l0 * V[i, 1] + l1 * V[j, 1] + l2 * V[k, 1]
        cfl = np.sqrt(u0 * u0 + u1 * u1) * dt / h[c]
        n = int(np.ceil(cfl / courant))
        n = min(max(n, 1), max_sub)
        nsub[p] = n
        ntot[p] = n


@njit(cache=True, fastmath=True)
def _advect(x, v, cell, nsub, ntot, dt, status, VA, V, A_time, points, cells, bary, nbr,
            edge_kind, n_own_cells, D):
    """X-IVAS (paper eq. 2.7): move along the streamlines of V and integrate the nodal
    acceleration A = (g - Pi) / rho along the same path, with midpoint sub-steps (V, A: the
    step-n fields, or their extrapolation to t^{n+1/2}: see solver.py; VA = cell_forms of
    [V, A], V nodal for the particles held at a boundary).

    Works on particles with status ACTIVE or UNLOCATED; leaves each DONE (in an owned cell),
    MIGRATE (in a ghost cell: the owner continues from the same state), UNLOCATED (its new
    position lies beyond this rank's cells: the owner of `cell` finishes the location) or OUTFLOW.
    A particle pushed into a velocity boundary (a wall, or a stretch the fluid leaves through) is
    held just inside it for the rest of the step and takes the local velocity V(x_b) plus the
    rest of dt times A_time(x_b), the boundary value's local rate dV_D/dt (it no longer moves
    with the fluid, so the material acceleration A does not apply): the discrete V^n is tangent
    to walls only at the nodes, and momentum carried into a wall would come back through the
    projection as a spurious force.
    Returns the number of sub-steps taken and of halo overruns (a midpoint beyond the ghost layer,
    integrated with an Euler sub-step instead).
    """
    d = len(D)
    px = np.empty(d)        # position, velocity of the particle
    pv = np.empty(d)
    u = np.empty(d)         # V, A at the midpoint
    acc = np.empty(d)
    mx = np.empty(d)        # midpoint, new position
    nx = np.empty(d)
    lam = np.empty(d + 1)   # coordinates of px (an UNLOCATED walk), mx, nx (clamps, held)
    mlam = np.empty(d + 1)
    nlam = np.empty(d + 1)
    taken = 0
    overruns = 0
    for p in range(len(cell)):
        st = status[p]
        if st != ACTIVE and st != UNLOCATED:
            continue
        c = cell[p]
        for a in range(d):
            px[a] = x[p, a]
            pv[a] = v[p, a]
        n_left = nsub[p]
        hs = dt / max(ntot[p], 1)      # (ntot = 0 only in a state no step has begun)
        if st == UNLOCATED:
            r, c = _walk(c, px, bary, nbr, edge_kind, lam, D)
            if r == HIT_OPEN:
                status[p] = OUTFLOW
                continue
            if r == HIT_HALO:
                cell[p] = c
                continue
            if r == HIT_WALL:
                _clamp(points, cells, c, lam, px, D)
                _held(V, A_time, cells, c, lam, n_left * hs, pv, acc, D)
                n_left = 0
            st = ACTIVE
        while n_left > 0:
            _affine(VA, c, 0, px, u, D)
            for a in range(d):
                mx[a] = px[a] + 0.5 * hs * u[a]
            r, cm = _walk(c, mx, bary, nbr, edge_kind, mlam, D)
            if r == HIT_HALO:
                if c >= n_own_cells:
                    st = MIGRATE
                    break
                overruns += 1
                cm = c
                for a in range(d):
                    mx[a] = px[a]
            elif r != FOUND:
                _clamp(points, cells, cm, mlam, mx, D)
            _affine(VA, cm, 0, mx, u, D)
            _affine(VA, cm, d, mx, acc, D)
            for a in range(d):
                nx[a] = px[a] + hs * u[a]
            # the end point is walked to from the midpoint's cell, which lies on the way (from c:
            # the same cells but a longer walk; jobs/bench_streamlines.py 30.0 -> 32.6 M in 2D)
            r, cn = _walk(cm, nx, bary, nbr, edge_kind, nlam, D)
            if r == HIT_HALO and c >= n_own_cells:
                st = MIGRATE
                break
            for a in range(d):
                pv[a] += hs * acc[a]
            n_left -= 1
            taken += 1
            if r == HIT_OPEN:
                st = OUTFLOW
                for a in range(d):
                    px[a] = nx[a]
                break
            if r == HIT_HALO:
                st = UNLOCATED
                for a in range(d):
                    px[a] = nx[a]
                c = cn
                break
            if r == HIT_WALL:
                _clamp(points, cells, cn, nlam, nx, D)
                _held(V, A_time, cells, cn, nlam, n_left * hs, pv, acc, D)
                n_left = 0
            for a in range(d):
                px[a] = nx[a]
            c = cn
        if st == ACTIVE:
            st = DONE if c < n_own_cells else MIGRATE
        status[p] = st
        cell[p] = c
        nsub[p] = n_left
        for a in range(d):
            x[p, a] = px[a]
            v[p, a] = pv[a]
    return taken, overruns


@njit(cache=True, inline="always")
def _held(V, A_time, cells, c, lam, rest, pv, work, D):
    """The velocity of a particle held at a velocity boundary for the time rest: V(x) plus
    rest * A_time(x)."""
    _interp(V, cells, c, lam, pv, D)
    _interp(A_time, cells, c, lam, work, D)
    for a in range(len(D)):
        pv[a] += rest * work[a]


def advect(x, v, cell, nsub, ntot, dt, status, V, A, points, cells, bary, nbr, edge_kind,
           n_own_cells, A_time=None, forms=None):
    """X-IVAS streamlines (see _advect): the kernel for the dimension of x.

    Triangles use _advect_tri, the same steps unrolled for three vertices with the point and
    its coordinates in registers: in 2D the generic _advect is about 30 % slower (24 against
    33 million sub-steps/s, jobs/bench_streamlines.py, one core), and with fastmath the
    compiler contracts the two into FMAs differently (a few ulps per step).  Every other kernel
    is generic.  A_time (default zero): dV_D/dt, for particles held at a velocity boundary.
    forms: cell_forms of [V, A] if the caller has them (the solver computes them once per step
    rather than once per migration round).
    """
    A_time = np.zeros_like(V) if A_time is None else A_time
    if forms is None:
        forms = cell_forms(np.hstack([V, A]), cells, bary)
    if x.shape[1] == 2:
        return _advect_tri(x, v, cell, nsub, ntot, float(dt), status, forms, V, A_time, points,
                           cells, bary, nbr, edge_kind, n_own_cells)
    return _advect(x, v, cell, nsub, ntot, float(dt), status, forms, V, A_time, points, cells,
                   bary, nbr, edge_kind, n_own_cells, _dim(x))


# ------------------------------------------------------------- the triangle streamline kernel
# Only the hot advect kernel is specialised (see advect); everything else is generic.

@njit(cache=True, inline="always")
def _lam_tri(bary, c, x, y):
    """Barycentric coordinates of (x, y) in cell c."""
    return (bary[c, 0, 0] + bary[c, 0, 1] * x + bary[c, 0, 2] * y,
            bary[c, 1, 0] + bary[c, 1, 1] * x + bary[c, 1, 2] * y,
            bary[c, 2, 0] + bary[c, 2, 1] * x + bary[c, 2, 2] * y)


@njit(cache=True, inline="always")
def _interp_tri(f, cells, c, l0, l1, l2):
    """P1 interpolation of the nodal field f (n, 2) in cell c."""
    i, j, k = cells[c, 0], cells[c, 1], cells[c, 2]
    return (l0 * f[i, 0] + l1 * f[j, 0] + l2 * f[k, 0],
            l0 * f[i, 1] + l1 * f[j, 1] + l2 * f[k, 1])


@njit(cache=True, inline="always")
def _affine_tri(C, c, o, x, y):
    """Fields o, o + 1 of the affine forms C (see cell_forms) in cell c at (x, y)."""
    return (C[c, o, 0] + C[c, o, 1] * x + C[c, o, 2] * y,
            C[c, o + 1, 0] + C[c, o + 1, 1] * x + C[c, o + 1, 2] * y)


@njit(cache=True, inline="always")
def _walk_tri(c, x, y, bary, nbr, edge_kind):
    """Walk from cell c towards (x, y) across the edge of most negative barycentric coordinate.

    Returns (result, cell, l0, l1, l2): FOUND with the containing cell and the coordinates there;
    HIT_WALL / HIT_OPEN and the last cell when the point lies beyond a wall / open boundary
    edge; HIT_HALO and the last local cell when the walk leaves this rank's cells.
    """
    for _ in range(MAX_WALK):
        l0, l1, l2 = _lam_tri(bary, c, x, y)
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
    l0, l1, l2 = _lam_tri(bary, c, x, y)
    return HIT_WALL, c, l0, l1, l2


@njit(cache=True, inline="always")
def _clamp_tri(points, cells, c, l0, l1, l2):
    """The point of cell c with coordinates clipped to >= 1e-6 and renormalised (a point beyond
    a wall is brought back just inside); returns (x, y, l0, l1, l2)."""
    l0, l1, l2 = max(l0, 1e-6), max(l1, 1e-6), max(l2, 1e-6)
    s = l0 + l1 + l2
    l0, l1, l2 = l0 / s, l1 / s, l2 / s
    i, j, k = cells[c, 0], cells[c, 1], cells[c, 2]
    return (l0 * points[i, 0] + l1 * points[j, 0] + l2 * points[k, 0],
            l0 * points[i, 1] + l1 * points[j, 1] + l2 * points[k, 1], l0, l1, l2)


@njit(cache=True, inline="always")
def _held_tri(V, A_time, cells, c, l0, l1, l2, rest):
    """_held for triangles."""
    ux, uy = _interp_tri(V, cells, c, l0, l1, l2)
    ax, ay = _interp_tri(A_time, cells, c, l0, l1, l2)
    return ux + rest * ax, uy + rest * ay


@njit(cache=True, fastmath=True)
def _advect_tri(x, v, cell, nsub, ntot, dt, status, VA, V, A_time, points, cells, bary, nbr,
                edge_kind, n_own_cells):
    """advect (see _advect) unrolled for triangles: (x, y) and (l0, l1, l2) as scalars."""
    taken = 0
    overruns = 0
    for p in range(len(cell)):
        st = status[p]
        if st != ACTIVE and st != UNLOCATED:
            continue
        c = cell[p]
        px, py = x[p, 0], x[p, 1]
        vx, vy = v[p, 0], v[p, 1]
        n_left = nsub[p]
        hs = dt / max(ntot[p], 1)      # (ntot = 0 only in a state no step has begun)
        if st == UNLOCATED:
            r, c, l0, l1, l2 = _walk_tri(c, px, py, bary, nbr, edge_kind)
            if r == HIT_OPEN:
                status[p] = OUTFLOW
                continue
            if r == HIT_HALO:
                cell[p] = c
                continue
            if r == HIT_WALL:
                px, py, l0, l1, l2 = _clamp_tri(points, cells, c, l0, l1, l2)
                vx, vy = _held_tri(V, A_time, cells, c, l0, l1, l2, n_left * hs)
                n_left = 0
            st = ACTIVE
        while n_left > 0:
            ux, uy = _affine_tri(VA, c, 0, px, py)
            mx = px + 0.5 * hs * ux
            my = py + 0.5 * hs * uy
            r, cm, m0, m1, m2 = _walk_tri(c, mx, my, bary, nbr, edge_kind)
            if r == HIT_HALO:
                if c >= n_own_cells:
                    st = MIGRATE
                    break
                overruns += 1
                cm, mx, my = c, px, py
            elif r != FOUND:
                mx, my, m0, m1, m2 = _clamp_tri(points, cells, cm, m0, m1, m2)
            ux, uy = _affine_tri(VA, cm, 0, mx, my)
            ax, ay = _affine_tri(VA, cm, 2, mx, my)
            nx = px + hs * ux
            ny = py + hs * uy
            r, cn, n0, n1, n2 = _walk_tri(cm, nx, ny, bary, nbr, edge_kind)   # (from cm: _advect)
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
                nx, ny, n0, n1, n2 = _clamp_tri(points, cells, cn, n0, n1, n2)
                vx, vy = _held_tri(V, A_time, cells, cn, n0, n1, n2, n_left * hs)
                n_left = 0
            px, py, c = nx, ny, cn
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


@njit(cache=True, fastmath=False)
def _subelement(x, cell, bary, D):
    """Sub-element (0 .. d: the vertex with the largest barycentric coordinate) of each particle."""
    d = len(D)
    xp = np.empty(d)
    lam = np.empty(d + 1)
    out = np.empty(len(cell), dtype=np.int64)
    for p in range(len(cell)):
        for a in range(d):
            xp[a] = x[p, a]
        _lam(bary, cell[p], xp, lam, D)
        out[p] = _argmax(lam, D)
    return out


@njit(cache=True, fastmath=False)
def _inside(x, p, bary, c, xp, lam, tol, D):
    """Whether particle p lies in cell c (barycentric coordinates >= -tol); lam gets them."""
    for a in range(len(D)):
        xp[a] = x[p, a]
    _lam(bary, c, xp, lam, D)
    lo = lam[0]
    for k in range(1, len(D) + 1):
        lo = min(lo, lam[k])
    return lo >= -tol


@njit(cache=True, fastmath=False)
def _audit(x, cell, bary, n_own_cells, tol, D):
    """Invariants of the particle set after a step: every particle sits in an owned cell and
    inside it (barycentric coordinates >= -tol), and the count per sub-element.  Returns
    (index of the first bad particle or -1, counts (n_own_cells, d + 1))."""
    d = len(D)
    xp = np.empty(d)
    lam = np.empty(d + 1)
    counts = np.zeros((n_own_cells, d + 1), dtype=np.int32)
    bad = -1
    for p in range(len(cell)):
        c = cell[p]
        if c < 0 or c >= n_own_cells:
            if bad < 0:
                bad = p
            continue
        if not _inside(x, p, bary, c, xp, lam, tol, D) and bad < 0:
            bad = p
        counts[c, _argmax(lam, D)] += 1
    return bad, counts


@njit(cache=True, fastmath=False)
def _interpolate(f, x, cell, cells, bary, out, D):
    """out[p] = P1 interpolation of the nodal field f (nl, d) at particle p."""
    d = len(D)
    xp = np.empty(d)
    lam = np.empty(d + 1)
    fp = np.empty(d)
    for p in range(len(cell)):
        for a in range(d):
            xp[a] = x[p, a]
        _lam(bary, cell[p], xp, lam, D)
        _interp(f, cells, cell[p], lam, fp, D)
        for a in range(d):
            out[p, a] = fp[a]


@njit(cache=True, fastmath=False)
def _correct(corr, V, alpha, x, cell, cells, bary, v, D):
    """v_p += corr(x_p), then with alpha > 0 v_p = (1 - alpha) v_p + alpha V(x_p)."""
    d = len(D)
    xp = np.empty(d)
    lam = np.empty(d + 1)
    fp = np.empty(d)
    gp = np.empty(d)
    keep = 1.0 - alpha
    for p in range(len(cell)):
        c = cell[p]
        for a in range(d):
            xp[a] = x[p, a]
        _lam(bary, c, xp, lam, D)
        _interp(corr, cells, c, lam, fp, D)
        if alpha > 0.0:
            _interp(V, cells, c, lam, gp, D)
            for a in range(d):
                v[p, a] = (v[p, a] + fp[a]) * keep + alpha * gp[a]
        else:
            for a in range(d):
                v[p, a] += fp[a]


def substeps(x, cell, V, dt, courant, max_sub, points, cells, bary, h, nsub, ntot, v=None,
             kick=None, coef=0.0):
    """Sub-steps per particle from its local Courant number |V| dt / h: nsub = ntot (at most
    max_sub <= MAX_SUBSTEPS; each dt / ntot long).  With a nodal field kick (nl, d), also
    v -= coef kick(x_p) in the same pass."""
    if kick is None:
        v, kick = np.empty((0, x.shape[1])), np.empty((0, x.shape[1]))
    elif kick.shape != V.shape or v.shape != x.shape:
        raise ValueError(f"substeps: kick {kick.shape} / v {v.shape} against V {V.shape} / x {x.shape}")
    if not 1 <= max_sub <= MAX_SUBSTEPS:
        raise ValueError(f"substeps: max_sub = {max_sub} outside [1, {MAX_SUBSTEPS}]")
    kick = np.ascontiguousarray(kick, dtype=np.float64)
    if x.shape[1] == 2:   # (1.4 times faster: 5.7 against 8.1 ms for 390k sorted particles)
        _substeps_tri(x, cell, V, float(dt), float(courant), int(max_sub), cells, bary, h, nsub,
                      ntot, v, kick, float(coef))
        return
    _substeps(x, cell, V, dt, courant, max_sub, points, cells, bary, h, nsub, ntot, v, kick,
              float(coef), _dim(x))


def subelement(x, cell, bary):
    """Sub-element (0 .. d: the vertex with the largest barycentric coordinate) of each particle."""
    return _subelement(x, cell, bary, _dim(x))


def audit(x, cell, bary, n_own_cells, tol):
    """(index of the first particle outside its owned cell or -1, counts (n_own_cells, d + 1))."""
    return _audit(x, cell, bary, n_own_cells, tol, _dim(x))


def interpolate(f, x, cell, cells, bary, out):
    """out[p] = P1 interpolation of the nodal field f (nl, d) at particle p (x (n, d))."""
    if f.shape[1] != x.shape[1]:
        raise ValueError(f"interpolate: field width {f.shape[1]} != dimension {x.shape[1]}")
    _interpolate(f, x, cell, cells, bary, out, _dim(x))


def correct(corr, V, alpha, x, cell, cells, bary, v):
    """The particle velocities' FLIP update with a PIC blend, in one pass: v_p += corr(x_p), then
    v_p = (1 - alpha) v_p + alpha V(x_p) if alpha > 0 (corr, V nodal (nl, d))."""
    if corr.shape != V.shape or V.shape[1] != x.shape[1] or v.shape != x.shape:
        raise ValueError(f"correct: corr {corr.shape}, V {V.shape}, v {v.shape}, x {x.shape}")
    _correct(np.ascontiguousarray(corr, dtype=np.float64), np.ascontiguousarray(V, dtype=np.float64),
             float(alpha), x, cell, cells, bary, v, _dim(x))


# ---------------------------------------------------------------------------- seeding
def n_pattern(d):
    """NPAT: pattern points (the most particles seeded) per sub-element."""
    return len(PATTERNS[d])


# sub-elements seeded per block: the seeding's index and coordinate arrays (about 130 bytes a
# new particle) live for one block at a time (DFG 3D-1Z's initial 1M particles a rank: a
# transient of 190 MB above the set's 75 MB before)
SEED_CHUNK = 16_384


def seed(mesh, counts_needed, step, first_pattern, V):
    """New particles: counts_needed (n_own_cells, d + 1) per owned sub-element, pattern points
    first_pattern[c, s], first_pattern + 1, ...; velocity interpolated from the nodal field V.
    Made block by block of SEED_CHUNK sub-elements into buffers sized once (with reserve's room
    to grow)."""
    d = mesh.points.shape[1]
    c, s = np.nonzero(counts_needed)
    n = counts_needed[c, s]
    out = Particles(0, dim=d)
    out.reserve(int(n.sum()))
    for lo in range(0, len(c), SEED_CHUNK):
        hi = min(lo + SEED_CHUNK, len(c))
        out.extend(_seed_block(mesh, c[lo:hi], s[lo:hi], n[lo:hi], step, first_pattern, V, d))
    return out


def _seed_block(mesh, c, s, n, step, first_pattern, V, d):
    """The particles of the sub-elements (c, s), n each (seed)."""
    pat = PATTERNS[d]
    c, s = np.repeat(c, n), np.repeat(s, n)
    start = np.repeat(np.cumsum(n) - n, n)
    j = first_pattern[c, s] + np.arange(len(c)) - start
    lam = np.empty((len(c), d + 1))
    for k in range(d + 1):  # pattern point of sub-element s, rotated so that it favours vertex s
        lam[np.arange(len(c)), (s + k) % (d + 1)] = pat[j, k]
    xy = lam[:, :1] * mesh.points[mesh.cells[c, 0]]      # (vertex by vertex: no (n, d + 1, d)
    for k in range(1, d + 1):                             # gather of the cells' points)
        xy += lam[:, k:k + 1] * mesh.points[mesh.cells[c, k]]
    pid = ((np.int64(step) * (d + 1) * mesh.n_cells + (d + 1) * mesh.cell_gid[c] + s) * len(pat)
           + j).astype(np.int64)
    p = Particles(len(c), dim=d, x=xy, pid=pid, cell=c)
    interpolate(V, p.x, p.cell, mesh.cells, mesh.bary, p.v)
    p.status[:] = DONE
    return p


@njit(cache=True, fastmath=False)
def _reseed_plan(x, cell, pid, bary, n_own_cells, pmax, tol, D):
    """Counts per owned sub-element (n_own_cells, d + 1), the particles to keep (in every
    sub-element with more than pmax, all but the pmax of smallest id) and the audit of the set:
    the index of the first particle not inside an owned cell (barycentric coordinates >= -tol),
    or -1.  A particle in a cell the rank does not own is kept and not counted; one outside its
    owned cell is counted in that cell (and may be deleted with the largest ids).  The audit is
    of the set before the deletions (the per-step check used to run after them)."""
    d = len(D)
    xp = np.empty(d)
    lam = np.empty(d + 1)
    n = len(cell)
    key = np.empty(n, dtype=np.int64)
    count = np.zeros(n_own_cells * (d + 1), dtype=np.int64)
    bad = -1
    for p in range(n):
        c = cell[p]
        if c < 0 or c >= n_own_cells:
            key[p] = -1
            if bad < 0:
                bad = p
            continue
        if not _inside(x, p, bary, c, xp, lam, tol, D) and bad < 0:
            bad = p
        key[p] = c * (d + 1) + _argmax(lam, D)
        count[key[p]] += 1
    keep = np.ones(n, dtype=np.bool_)
    # the particles of each over-full sub-element, gathered by key (CSR), then the largest ids out
    slot = np.full(len(count), -1, dtype=np.int64)
    n_over = 0
    for k in range(len(count)):
        if count[k] > pmax:
            slot[k] = n_over
            n_over += 1
    if n_over == 0:
        return count.reshape(n_own_cells, d + 1), keep, bad
    start = np.zeros(n_over + 1, dtype=np.int64)
    for k in range(len(count)):
        if slot[k] >= 0:
            start[slot[k] + 1] = count[k]
    for j in range(n_over):
        start[j + 1] += start[j]
    fill = start[:-1].copy()
    members = np.empty(start[-1], dtype=np.int64)
    for p in range(n):
        if key[p] < 0:
            continue
        j = slot[key[p]]
        if j >= 0:
            members[fill[j]] = p
            fill[j] += 1
    for k in range(len(count)):
        j = slot[k]
        if j < 0:
            continue
        for _ in range(count[k] - pmax):
            best = -1
            for q in range(start[j], start[j + 1]):
                p = members[q]
                if keep[p] and (best < 0 or pid[p] > pid[best]):
                    best = p
            keep[best] = False
        count[k] = pmax
    return count.reshape(n_own_cells, d + 1), keep, bad


class Reseeded(NamedTuple):
    """What reseed did and found: particles added and deleted; the first particle that was not
    inside an owned cell, as (id, position, local cell), or None; the count per owned
    sub-element after reseeding (n_own_cells, d + 1), the new particles counted where they lie."""
    added: int
    deleted: int
    stray: Optional[tuple]
    counts: np.ndarray


def reseed(mesh, parts, pmin, pmax, step, V, tol=1e-9):
    """Keep between pmin and pmax (pmin <= NPAT) particles in every owned sub-element.

    Empty-ish sub-elements get new particles (velocity from the nodal field V); over-full ones
    lose the particles with the largest ids.  The same pass audits the set (a particle outside
    its owned cell by more than tol in barycentric coordinates is reported, not moved): the
    per-step health check reads the result instead of a pass of its own.  Returns Reseeded.
    """
    d = mesh.points.shape[1]
    count, mask, bad = _reseed_plan(parts.x, parts.cell, parts.pid, mesh.bary, mesh.n_own_cells,
                                    pmax, tol, _dim(parts.x))
    stray = (None if bad < 0 else
             (int(parts.pid[bad]), parts.x[bad].copy(), int(parts.cell[bad])))
    deleted = len(mask) - int(np.count_nonzero(mask))
    need = np.maximum(pmin - count, 0)
    new = (seed(mesh, need, step, np.minimum(count, n_pattern(d) - need), V) if need.any()
           else Particles(dim=d))
    if len(new):            # the new particles counted where they actually lie
        np.add.at(count, (new.cell, subelement(new.x, new.cell, mesh.bary)), 1)
    if deleted or len(new):
        parts.replace(mask, new)        # one copy of the particle arrays
    return Reseeded(len(new), deleted, stray, count)


def initial_particles(mesh, per_sub, V):
    need = np.full((mesh.n_own_cells, mesh.points.shape[1] + 1), per_sub, dtype=np.int64)
    return seed(mesh, need, 0, np.zeros_like(need), V)


@njit(cache=True, fastmath=False)
def _locate_inside(c, xp, points, cells, bary, nbr, edge_kind, lam, D):
    """Locate the point xp from cell c; lam gets its coordinates.  Returns (code, cell): 0 found,
    1 beyond the domain's boundary (xp is then clamped just inside it), 2 beyond this rank's
    cells."""
    r, c = _walk(c, xp, bary, nbr, edge_kind, lam, D)
    if r == HIT_HALO:
        return 2, c
    if r != FOUND:
        _clamp(points, cells, c, lam, xp, D)
        return 1, c
    return 0, c


@njit(cache=True, inline="always")
def _dist(x, y):
    s = 0.0
    for a in range(len(x)):
        s += (x[a] - y[a]) ** 2
    return np.sqrt(s)


# the state of a path traced back from a node (backtrack.py): position, local cell, the
# acceleration integrated so far, the velocity at the node, the time spent inside the domain,
# the sub-steps left and their length, its status (ACTIVE; DONE with out set; MIGRATE: to be
# continued by the owner of `cell`; GONE: left this rank's cells from an owned cell, the node
# keeps its fallback) and the value it brings (out)
# a back-traced sub-step runs at most this many sizes of the cell it starts in (else the rest of
# the path is split), and a path takes at most BACKTRACK_MAX_LEFT sub-steps
BACKTRACK_RUN = 0.5
BACKTRACK_MAX_LEFT = 1 << 20
PATH_FIELDS = {"x": (np.float64, VEC), "cell": (np.int32, 0), "g": (np.float64, VEC),
               "u0": (np.float64, VEC), "elapsed": (np.float64, 0), "left": (np.int32, 0),
               "hs": (np.float64, 0), "status": (np.int8, 0), "out": (np.float64, VEC)}


def new_paths(n, d):
    """Zeroed arrays for n paths in d dimensions (PATH_FIELDS)."""
    return {k: np.zeros((n, d) if w == VEC else n, dtype=t) for k, (t, w) in PATH_FIELDS.items()}


@njit(cache=True, fastmath=False)
def _backtrack_start(nodes, node_cell, V, dt, courant, max_sub, points, cells, bary, node_h,
                     x, cell, u0, left, hs, D):
    """The paths' first state: at the node, in a cell of it, with the velocity there and the
    sub-steps its speed and the smallest cell around it ask for."""
    d = len(D)
    px = np.empty(d)
    u = np.empty(d)
    lam = np.empty(d + 1)
    for q in range(len(nodes)):
        i = nodes[q]
        c = node_cell[i]
        for a in range(d):
            px[a] = points[i, a]
            x[q, a] = px[a]
        _lam(bary, c, px, lam, D)
        _interp(V, cells, c, lam, u, D)
        for a in range(d):
            u0[q, a] = u[a]
        n = int(np.ceil(_dist(u, np.zeros(d)) * dt / (courant * node_h[i])))
        n = min(max(n, 1), max_sub)
        cell[q] = c
        left[q] = n
        hs[q] = dt / n


@njit(cache=True, fastmath=False)
def _backtrack_paths(x, cell, g, u0, elapsed, left, hs, status, out, V, A, A_time, dt, points,
                     cells, bary, h_cell, nbr, edge_kind, n_own_cells, D):
    """Semi-Lagrangian value for nodes that no particle reached: follow the streamline of V
    backwards from the node for dt (midpoint sub-steps) and set out = V(x_d) - V(x_i) plus the
    acceleration A integrated along the path, i.e. the increment a particle arriving at the
    node would have brought.  A path that reaches the domain's boundary before dt (the fluid
    entered there) stops at the entry point x_b and takes V(x_b) plus the rest of dt times
    A_time(x_b), the local rate dV_D/dt of the boundary value: before it entered, that fluid
    did not move through the mesh.

    The sub-steps are sized at the node (_backtrack_start); a sub-step that would run further
    than BACKTRACK_RUN times the size of the cell it starts in (the path met faster flow or
    smaller cells) splits the rest of the path into that many times more, shorter sub-steps.
    The rule reads only the path's own state, so every partition takes the same sub-steps, and
    it keeps each within the ghost layer of the cell it starts in.

    Works on the ACTIVE paths.  A sub-step that leaves this rank's cells from a ghost cell is
    left to that cell's owner (MIGRATE, with the state at the sub-step's start: the owner
    repeats it with the same numbers, so the value does not depend on the partition); one that
    leaves them from an owned cell (still longer than the ghost layer: cells around it much
    smaller than it) ends the path (GONE).  The others end DONE with out set."""
    d = len(D)
    px = np.empty(d)
    sx = np.empty(d)
    mx = np.empty(d)
    u = np.empty(d)
    acc = np.empty(d)
    gp = np.empty(d)
    zero = np.zeros(d)
    lam = np.empty(d + 1)
    mlam = np.empty(d + 1)
    for q in range(len(cell)):
        if status[q] != ACTIVE:
            continue
        c = cell[q]
        for a in range(d):
            px[a] = x[q, a]
            gp[a] = g[q, a]
        el = elapsed[q]
        n_left = left[q]
        h = hs[q]
        _lam(bary, c, px, lam, D)
        code = 0
        st = DONE
        while n_left > 0:
            _interp(V, cells, c, lam, u, D)
            run = _dist(u, zero) * h
            reach = BACKTRACK_RUN * h_cell[c]
            if run > reach and n_left < BACKTRACK_MAX_LEFT:
                k = min(int(np.ceil(run / reach)), BACKTRACK_MAX_LEFT // n_left)
                n_left *= k
                h /= k
            for a in range(d):
                mx[a] = px[a] - 0.5 * h * u[a]
            code, cm = _locate_inside(c, mx, points, cells, bary, nbr, edge_kind, mlam, D)
            if code == 2:
                st = MIGRATE if c >= n_own_cells else GONE
                break
            if code == 1:     # entered in the first half of this sub-step: at mx (clamped)
                _interp(A, cells, c, lam, acc, D)
                tau = min(_dist(mx, px) / max(_dist(u, zero), 1e-300), h)
                for a in range(d):
                    gp[a] += tau * acc[a]
                    px[a] = mx[a]
                el += tau
                c = cm
                for k in range(d + 1):
                    lam[k] = mlam[k]
                break
            _interp(V, cells, cm, mlam, u, D)
            _interp(A, cells, cm, mlam, acc, D)
            for a in range(d):
                sx[a] = px[a]                 # the sub-step's start
                px[a] = px[a] - h * u[a]
            code, cn = _locate_inside(c, px, points, cells, bary, nbr, edge_kind, lam, D)
            if code == 2:
                for a in range(d):
                    px[a] = sx[a]
                st = MIGRATE if c >= n_own_cells else GONE
                break
            tau = h if code != 1 else min(_dist(px, sx) / max(_dist(u, zero), 1e-300), h)
            for a in range(d):
                gp[a] += tau * acc[a]
            el += tau
            c = cn
            n_left -= 1
            if code != 0:
                break
        status[q] = st
        if st == MIGRATE:
            cell[q] = c
            elapsed[q] = el
            left[q] = n_left
            hs[q] = h
            for a in range(d):
                x[q, a] = px[a]
                g[q, a] = gp[a]
        if st != DONE:
            continue
        _interp(V, cells, c, lam, u, D)
        if code == 1:
            _interp(A_time, cells, c, lam, acc, D)
            for a in range(d):
                u[a] += (dt - el) * acc[a]
        for a in range(d):
            out[q, a] = u[a] + gp[a] - u0[q, a]


def backtrack_start(paths, nodes, node_cell, V, dt, courant, max_sub, points, cells, bary,
                    node_h):
    """Fill `paths` (new_paths(len(nodes), d)) with the first state of each node's path."""
    p = paths
    _backtrack_start(nodes, node_cell, V, float(dt), courant, max_sub, points, cells, bary,
                     node_h, p["x"], p["cell"], p["u0"], p["left"], p["hs"], _dim(points))
    p["status"][:] = ACTIVE


def backtrack_paths(paths, V, A, A_time, dt, points, cells, bary, h, nbr, edge_kind,
                    n_own_cells):
    """Advance the ACTIVE paths (see _backtrack_paths; h: the cells' sizes)."""
    p = paths
    _backtrack_paths(p["x"], p["cell"], p["g"], p["u0"], p["elapsed"], p["left"], p["hs"],
                     p["status"], p["out"], V, A, A_time, float(dt), points, cells, bary, h, nbr,
                     edge_kind, n_own_cells, _dim(points))


def backtrack(nodes, node_cell, V, A, dt, courant, max_sub, points, cells, bary, h, nbr,
              edge_kind, node_h, out, A_time=None):
    """The paths of `nodes` on these cells alone (backtrack.trace continues them on other
    ranks): out[i] for each path that ends here; returns the number of the others (their
    nodes keep the value in out).  A_time defaults to zero."""
    A_time = np.zeros_like(V) if A_time is None else A_time
    paths = new_paths(len(nodes), points.shape[1])
    backtrack_start(paths, nodes, node_cell, V, dt, courant, max_sub, points, cells, bary, node_h)
    backtrack_paths(paths, V, A, A_time, dt, points, cells, bary, h, nbr, edge_kind, len(cells))
    done = paths["status"] == DONE
    out[nodes[done]] = paths["out"][done]
    return int((~done).sum())
