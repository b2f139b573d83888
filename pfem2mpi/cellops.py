"""The constant operators of the step applied cell by cell, without storing their matrices.

Each kernel adds, over the local cells (owned and ghost: every cell around an owned node is
local), the element matrix of fem.py times the nodal values, and returns the sums on all local
nodes; the rows of the owned nodes are complete (the ghost nodes' are partial and not used).
Stored as PETSc matrices, K, M, G, C, S, S_Pi and the two Dirichlet lifts were most of a 3D
run's memory (about 12 KB per node: 3 x 3 blocks of about 15 neighbours for K and M); only the
two systems that are solved (stages IV and V) are assembled now.

P1 simplices with n = d + 1 vertices, grad (cells, n, d) the shape-function gradients, vol the
cell measures (fem.py has the same matrices entry by entry, and the tests compare the two):
  gradient    (G p)_i      = sum_K |K|/n grad p_K
  divergence  (C V)_q      = sum_K |K|/n div V_K
  laplace     (L p)_q      = sum_K w_K |K| grad N_q . grad p_K            (w_K a per-cell weight)
  stab        (S p - S_Pi Pi)_q = sum_K tau_K |K| grad N_q . (grad p_K - mean of Pi over K)
  viscous     (K V)_(i,a)  = sum_K mu |K| sum_b dN_i/dx_b (du_a/dx_b + du_b/dx_a)
  mass        (M V)_i      = sum_K |K| / (n (n + 1)) (sum_j V_j + V_i)
"""
import numpy as np
from numba import njit


@njit(cache=True)
def gradient(cells, vol, grad, p, out):
    """out (nodes, d) = G p, p (nodes,)."""
    nc, n = cells.shape
    d = grad.shape[2]
    out[:] = 0.0
    for c in range(nc):
        w = vol[c] / n
        for a in range(d):
            g = 0.0
            for j in range(n):
                g += grad[c, j, a] * p[cells[c, j]]
            for i in range(n):
                out[cells[c, i], a] += w * g
    return out


@njit(cache=True)
def divergence(cells, vol, grad, V, out):
    """out (nodes,) = C V, V (nodes, d)."""
    nc, n = cells.shape
    d = grad.shape[2]
    out[:] = 0.0
    for c in range(nc):
        dv = 0.0
        for j in range(n):
            for b in range(d):
                dv += grad[c, j, b] * V[cells[c, j], b]
        w = vol[c] / n * dv
        for q in range(n):
            out[cells[c, q]] += w
    return out


@njit(cache=True)
def laplace(cells, vol, grad, weight, p, out):
    """out (nodes,) = sum over cells of weight_K int_K grad N . grad p, p (nodes,)."""
    nc, n = cells.shape
    d = grad.shape[2]
    gp = np.zeros(d)
    out[:] = 0.0
    for c in range(nc):
        for b in range(d):
            gp[b] = 0.0
            for j in range(n):
                gp[b] += grad[c, j, b] * p[cells[c, j]]
        w = weight[c] * vol[c]
        for q in range(n):
            s = 0.0
            for b in range(d):
                s += grad[c, q, b] * gp[b]
            out[cells[c, q]] += w * s
    return out


@njit(cache=True)
def stab(cells, vol, grad, tau, p, Pi, out):
    """out (nodes,) = S p - S_Pi Pi: int tau grad q . (grad p - Pi), Pi (nodes, d) nodal."""
    nc, n = cells.shape
    d = grad.shape[2]
    r = np.zeros(d)
    out[:] = 0.0
    for c in range(nc):
        for b in range(d):
            gp = 0.0
            pm = 0.0
            for j in range(n):
                gp += grad[c, j, b] * p[cells[c, j]]
                pm += Pi[cells[c, j], b]
            r[b] = gp - pm / n
        w = tau[c] * vol[c]
        for q in range(n):
            s = 0.0
            for b in range(d):
                s += grad[c, q, b] * r[b]
            out[cells[c, q]] += w * s
    return out


@njit(cache=True)
def viscous_mass(cells, vol, grad, mu, m, V, out):
    """out (nodes, d) = K V + m M V (mu the viscosity of K, m the weight of the mass)."""
    nc, n = cells.shape
    d = grad.shape[2]
    gu = np.zeros((d, d))
    sv = np.zeros(d)
    cm = 1.0 / (n * (n + 1))
    out[:] = 0.0
    for c in range(nc):
        for a in range(d):
            sv[a] = 0.0
            for b in range(d):
                gu[a, b] = 0.0
            for j in range(n):
                vj = V[cells[c, j], a]
                sv[a] += vj
                for b in range(d):
                    gu[a, b] += vj * grad[c, j, b]
        wk = mu * vol[c]
        wm = m * vol[c] * cm
        for i in range(n):
            ni = cells[c, i]
            for a in range(d):
                s = 0.0
                for b in range(d):
                    s += grad[c, i, b] * (gu[a, b] + gu[b, a])
                out[ni, a] += wk * s + wm * (sv[a] + V[ni, a])
    return out


def warm(cells, vol, grad):
    """Compile (or load) every kernel for these arrays' types (a mesh's cells, area, grad)."""
    nn, d = int(cells.max()) + 1, grad.shape[2]
    p, V = np.ones(nn), np.ones((nn, d))
    gradient(cells, vol, grad, p, np.empty((nn, d)))
    divergence(cells, vol, grad, V, np.empty(nn))
    laplace(cells, vol, grad, vol, p, np.empty(nn))
    stab(cells, vol, grad, vol, p, V, np.empty(nn))
    viscous_mass(cells, vol, grad, 1.0, 1.0, V, np.empty((nn, d)))
