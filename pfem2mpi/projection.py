"""Particle -> node projection over the sub-element shadow regions (paper, section 3.1).

The shadow region of node i is the union of the sub-elements of i in the cells around it.  For
each node we fit, by weighted least squares over the particles in its shadow region, a linear
field f(x) = a + b . (x - x_i) to the particle values (weights lambda_i(x_p), the node's shape
function at the particle) and keep a: a linear particle field is projected exactly.  Where the
particles cannot support a linear fit (fewer than three or nearly collinear, e.g. at a corner)
the weighted mean is used.  Particle moments are summed over ranks before the fit.

A node no particle reaches gets the value `fallback` given by the caller.  The solver passes the
semi-Lagrangian increment of a virtual particle arriving at the node (particles.backtrack), and
dt a^n (V^n advanced by its acceleration only) where that path leaves the rank's cells.
"""
import numpy as np
from numba import njit

from .parallel import sum_ghosts

NMOM = 12  # S0, S1 (2), S2 (3), F0 (2), F1 (2x2)


@njit(cache=True)
def moments(x, f, cell, cells, bary, points, mom):
    """Add each particle's weighted moments to the node of its sub-element."""
    lam = np.empty(3)
    for p in range(len(cell)):
        c = cell[p]
        k = 0
        for j in range(3):
            lam[j] = bary[c, j, 0] + bary[c, j, 1] * x[p, 0] + bary[c, j, 2] * x[p, 1]
        if lam[1] > lam[k]:
            k = 1
        if lam[2] > lam[k]:
            k = 2
        i = cells[c, k]
        w = lam[k]
        dx = x[p, 0] - points[i, 0]
        dy = x[p, 1] - points[i, 1]
        m = mom[i]
        m[0] += w
        m[1] += w * dx
        m[2] += w * dy
        m[3] += w * dx * dx
        m[4] += w * dx * dy
        m[5] += w * dy * dy
        for a in range(2):
            m[6 + a] += w * f[p, a]
            m[8 + 2 * a] += w * f[p, a] * dx
            m[9 + 2 * a] += w * f[p, a] * dy


@njit(cache=True)
def fit(mom, fallback, out, min_det):
    """Nodal values from moments (see module docstring); fallback where no particle came."""
    for i in range(mom.shape[0]):
        m = mom[i]
        s0 = m[0]
        if s0 <= 0.0:
            out[i, 0] = fallback[i, 0]
            out[i, 1] = fallback[i, 1]
            continue
        # centred, scaled second moments: is a linear fit well posed?
        mx, my = m[1] / s0, m[2] / s0
        cxx = m[3] / s0 - mx * mx
        cxy = m[4] / s0 - mx * my
        cyy = m[5] / s0 - my * my
        r2 = m[3] / s0 + m[5] / s0
        det = cxx * cyy - cxy * cxy
        if r2 <= 0.0 or det <= min_det * r2 * r2:
            out[i, 0] = m[6] / s0
            out[i, 1] = m[7] / s0
            continue
        # a = mean(f) - b . mean(d) with b = C^-1 cov(d, f)
        for a in range(2):
            fm = m[6 + a] / s0
            cfx = m[8 + 2 * a] / s0 - fm * mx
            cfy = m[9 + 2 * a] / s0 - fm * my
            bx = (cyy * cfx - cxy * cfy) / det
            by = (-cxy * cfx + cxx * cfy) / det
            out[i, a] = fm - bx * mx - by * my


def project(mesh, parts_x, values, cell, mom_vec, fallback, linear=True, min_det=1e-3):
    """Project particle `values` (n, 2) to the local nodes; returns (nodal (nl, 2), empty), with
    `empty` the owned nodes that no particle reached (they hold `fallback`).

    mom_vec: a ghosted PETSc vector of block size NMOM over the nodes (reused between calls).
    """
    with mom_vec.localForm() as lf:
        mom = lf.array.reshape(-1, NMOM)
        mom[:] = 0.0
        moments(parts_x, values, cell, mesh.cells, mesh.bary, mesh.points, mom)
    sum_ghosts(mom_vec)
    if not linear:
        min_det = np.inf
    out = np.empty((len(mesh.points), 2))
    with mom_vec.localForm() as lf:
        mom = lf.array.reshape(-1, NMOM)
        fit(mom, fallback, out, min_det)
        empty = np.flatnonzero(mom[:mesh.n_own_nodes, 0] <= 0.0)
    return out, empty
