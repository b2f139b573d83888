"""Particle -> node projection over the sub-element shadow regions (paper, section 3.1).

The shadow region of node i is the union of the sub-elements of i in the cells around it.  For
each node we fit, by weighted least squares over the particles in its shadow region, a linear
field f(x) = a + b . (x - x_i) to the particle values (weights lambda_i(x_p), the node's shape
function at the particle) and keep a: a linear particle field is projected exactly.  Where the
particles cannot support a linear fit (fewer than d + 1, or nearly collinear / coplanar, e.g. at
a corner: the centred second-moment matrix C has det C <= min_det r2^d, r2 its trace with the
mean offset restored) the weighted mean is used.  One code path for d = 2 and 3: d + 1 unknowns
(the mean and the gradient) per value component.  Particle moments are summed over ranks before the fit.

A node no particle reaches gets the value `fallback` given by the caller.  The solver passes the
semi-Lagrangian increment of a virtual particle arriving at the node (particles.backtrack), and
dt a^n (V^n advanced by its acceleration only) where that path leaves the rank's cells.
"""
import numpy as np
from numba import njit

from .parallel import sum_ghosts
from .particles import DIM, _interp


def nmom(d):
    """Moments per node in d dimensions (d-component values): S0, S1 (d), S2 (the upper triangle
    of the d x d second moments, row by row), F0 (d), F1 (d x d: F1[a, b] = sum w f_a dx_b)."""
    return 1 + d + d * (d + 1) // 2 + d + d * d


NMOM = nmom(2)  # 12 in 2D: S0, S1 (2), S2 (3: xx, xy, yy), F0 (2), F1 (2x2)


@njit(cache=True, inline="always")
def _offsets(d):
    """Where S2, F0 and F1 start in a node's moments."""
    s2 = 1 + d
    f0 = s2 + d * (d + 1) // 2
    return s2, f0, f0 + d


# the kernels take the dimension as D = particles.DIM[d] (d = len(D) a compile-time constant)
@njit(cache=True, fastmath=False)
def _moments(x, f, cell, cells, bary, points, mom, minus, D):
    """Add each particle's weighted moments to the node of its sub-element; the value is f_p,
    or f_p - minus(x_p) if the nodal field minus (nl, d) is not empty."""
    d = len(D)
    s2, f0, f1 = _offsets(d)
    lam = np.empty(d + 1)
    dx = np.empty(d)
    fp = np.empty(d)
    sub = minus.shape[0] > 0
    for p in range(len(cell)):
        c = cell[p]
        k = 0
        for j in range(d + 1):
            s = bary[c, j, 0]
            for a in range(d):
                s += bary[c, j, 1 + a] * x[p, a]
            lam[j] = s
        for j in range(1, d + 1):
            if lam[j] > lam[k]:
                k = j
        if sub:
            _interp(minus, cells, c, lam, fp, D)
            for a in range(d):
                fp[a] = f[p, a] - fp[a]
        else:
            for a in range(d):
                fp[a] = f[p, a]
        i = cells[c, k]
        w = lam[k]
        for a in range(d):
            dx[a] = x[p, a] - points[i, a]
        m = mom[i]
        m[0] += w
        for a in range(d):
            m[1 + a] += w * dx[a]
        q = s2
        for a in range(d):
            for b in range(a, d):
                m[q] += w * dx[a] * dx[b]
                q += 1
        for a in range(d):
            m[f0 + a] += w * fp[a]
            for b in range(d):
                m[f1 + d * a + b] += w * fp[a] * dx[b]


@njit(cache=True, inline="always")
def _adjugate(C, adj, D):
    """adj = the adjugate of the symmetric d x d matrix C (d = 2, 3); returns det C."""
    d = len(D)
    if d == 2:
        adj[0, 0] = C[1, 1]
        adj[0, 1] = -C[0, 1]
        adj[1, 0] = -C[1, 0]
        adj[1, 1] = C[0, 0]
        return C[0, 0] * C[1, 1] - C[0, 1] * C[1, 0]
    for i in range(3):
        i1, i2 = (i + 1) % 3, (i + 2) % 3
        for j in range(3):
            j1, j2 = (j + 1) % 3, (j + 2) % 3
            adj[j, i] = C[i1, j1] * C[i2, j2] - C[i1, j2] * C[i2, j1]
    return C[0, 0] * adj[0, 0] + C[0, 1] * adj[1, 0] + C[0, 2] * adj[2, 0]


@njit(cache=True, fastmath=False)
def _fit(mom, fallback, out, min_det, D):
    """Nodal values from moments (see module docstring); fallback where no particle came."""
    d = len(D)
    s2, f0, f1 = _offsets(d)
    mean = np.empty(d)
    C = np.empty((d, d))
    adj = np.empty((d, d))
    cf = np.empty(d)
    for i in range(mom.shape[0]):
        m = mom[i]
        s0 = m[0]
        if s0 <= 0.0:
            for a in range(d):
                out[i, a] = fallback[i, a]
            continue
        # centred, scaled second moments: is a linear fit well posed?
        for a in range(d):
            mean[a] = m[1 + a] / s0
        q = s2
        r2 = 0.0
        for a in range(d):
            for b in range(a, d):
                C[a, b] = m[q] / s0 - mean[a] * mean[b]
                C[b, a] = C[a, b]
                if b == a:
                    r2 = m[q] / s0 if a == 0 else r2 + m[q] / s0
                q += 1
        det = _adjugate(C, adj, D)
        tol = min_det
        for a in range(d):
            tol *= r2                  # min_det r2^d: det scales as length^(2d)
        if r2 <= 0.0 or det <= tol:
            for a in range(d):
                out[i, a] = m[f0 + a] / s0
            continue
        # a = mean(f) - b . mean(d) with b = C^-1 cov(d, f)
        for a in range(d):
            fm = m[f0 + a] / s0
            for b in range(d):
                cf[b] = m[f1 + d * a + b] / s0 - fm * mean[b]
            o = fm
            for b in range(d):
                g = adj[b, 0] * cf[0]
                for e in range(1, d):
                    g += adj[b, e] * cf[e]
                o -= (g / det) * mean[b]
            out[i, a] = o


def moments(x, f, cell, cells, bary, points, mom, minus=None):
    """Add each particle's weighted moments (x, f (n, d)) to the node of its sub-element; with a
    nodal field minus (nl, d) the value projected is f_p - minus(x_p)."""
    if minus is None:
        minus = np.empty((0, x.shape[1]))
    elif minus.shape != (len(points), x.shape[1]):
        raise ValueError(f"moments: minus {minus.shape}, expected {(len(points), x.shape[1])}")
    else:
        minus = np.ascontiguousarray(minus, dtype=np.float64)
    _moments(x, f, cell, cells, bary, points, mom, minus, DIM[x.shape[1]])


def fit(mom, fallback, out, min_det):
    """Nodal values out (nl, d) from moments (nl, nmom(d)); fallback where no particle came."""
    _fit(mom, fallback, out, min_det, DIM[out.shape[1]])


# the linear fit's conditioning threshold det(C) / r2^d, by dimension: a well spread cloud gives
# about 1/4 in 2D and 1/27 in 3D, so the 3D threshold is the 2D one scaled by (1/27) / (1/4)
MIN_DET = {2: 1e-3, 3: 1.5e-4}


def project(mesh, parts_x, values, cell, mom_vec, fallback, linear=True, min_det=None, minus=None):
    """Project particle `values` (n, d) to the local nodes (minus a nodal field `minus` (nl, d)
    interpolated at the particles, if given: the increments v_p - V(x_p) without a copy of the
    particle set); returns (nodal (nl, d), empty), with `empty` the owned nodes that no particle
    reached (they hold `fallback` (nl, d)).
    min_det: the conditioning threshold of the linear fit (default MIN_DET[d]).

    mom_vec: a ghosted PETSc vector of block size nmom(d) over the nodes (reused between calls).
    """
    d = mesh.points.shape[1]
    nm = nmom(d)
    if min_det is None:
        min_det = MIN_DET[d]
    with mom_vec.localForm() as lf:
        mom = lf.array.reshape(-1, nm)
        mom[:] = 0.0
        moments(parts_x, values, cell, mesh.cells, mesh.bary, mesh.points, mom, minus)
    sum_ghosts(mom_vec)
    if not linear:
        min_det = np.inf
    out = np.empty((len(mesh.points), d))
    with mom_vec.localForm() as lf:
        mom = lf.array.reshape(-1, nm)
        fit(mom, fallback, out, min_det)
        empty = np.flatnonzero(mom[:mesh.n_own_nodes, 0] <= 0.0)
    return out, empty
