"""Constant operators applied cell by cell, without a stored matrix (issue 14: memory).  Every
cell of an owned node is local (the one-cell ghost layer, mesh.py), so the owned rows of a
product are complete from the local cells given an input whose ghost values are current: no
message is sent and nothing but the mesh is read.  The numbers are the assembled matrix's
(fem.py) up to the order of the sums."""
import numpy as np
from numba import njit

from .particles import DIM


# The per-cell velocity gradient G (d x d) lives in scalars: as a small array (even of a
# compile-time size, particles.DIM) it kept the kernel 3x slower than PETSc's SpMV of the stored
# matrix (32 against 9.6 ms on 267k tetrahedra); in scalars it is about as fast.  So this
# kernel alone is written out per simplex (DEVELOPERS: specialise a hot kernel where measured).

@njit(cache=True, fastmath=True)
def _viscous_tri(cells, vol, bary, mu, u, out):
    out[:] = 0.0
    for c in range(cells.shape[0]):
        g00 = g01 = g10 = g11 = 0.0
        for j in range(3):
            k = cells[c, j]
            bx, by = bary[c, j, 1], bary[c, j, 2]
            g00 += u[k, 0] * bx
            g01 += u[k, 0] * by
            g10 += u[k, 1] * bx
            g11 += u[k, 1] * by
        w = mu * vol[c]
        sxx, syy, sxy = 2.0 * w * g00, 2.0 * w * g11, w * (g01 + g10)
        for i in range(3):
            k = cells[c, i]
            bx, by = bary[c, i, 1], bary[c, i, 2]
            out[k, 0] += bx * sxx + by * sxy
            out[k, 1] += bx * sxy + by * syy


@njit(cache=True, fastmath=True)
def _viscous_tet(cells, vol, bary, mu, u, out):
    out[:] = 0.0
    for c in range(cells.shape[0]):
        g00 = g01 = g02 = g10 = g11 = g12 = g20 = g21 = g22 = 0.0
        for j in range(4):
            k = cells[c, j]
            u0, u1, u2 = u[k, 0], u[k, 1], u[k, 2]
            bx, by, bz = bary[c, j, 1], bary[c, j, 2], bary[c, j, 3]
            g00 += u0 * bx
            g01 += u0 * by
            g02 += u0 * bz
            g10 += u1 * bx
            g11 += u1 * by
            g12 += u1 * bz
            g20 += u2 * bx
            g21 += u2 * by
            g22 += u2 * bz
        w = mu * vol[c]
        sxx, syy, szz = 2.0 * w * g00, 2.0 * w * g11, 2.0 * w * g22
        sxy, sxz, syz = w * (g01 + g10), w * (g02 + g20), w * (g12 + g21)
        for i in range(4):
            k = cells[c, i]
            bx, by, bz = bary[c, i, 1], bary[c, i, 2], bary[c, i, 3]
            out[k, 0] += bx * sxx + by * sxy + bz * sxz
            out[k, 1] += bx * sxy + by * syy + bz * syz
            out[k, 2] += bx * sxz + by * syz + bz * szz


def viscous_apply(cells, vol, bary, mu, u, out, D):
    """out (n_local, d) = K u for every local node (complete at the owned ones), K the
    symmetric-gradient viscous matrix of fem.element_viscous: with the cell's velocity gradient
    G_ab = sum_j u_ja dN_j/dx_b, (K u)_ia = mu |K| sum_b dN_i/dx_b (G_ab + G_ba)."""
    (_viscous_tri if len(D) == 2 else _viscous_tet)(cells, vol, bary, mu, u, out)


# The scalar-field operators need no small array (each component is formed and scattered at
# once), so one kernel serves triangles and tetrahedra, compiled per dimension (D = DIM[d], as
# the particle kernels: with d read from an array shape they were 4-20 times slower than SpMV).

@njit(cache=True, fastmath=True)
def gradient_apply(cells, vol, bary, p, out, D):
    """out (n_local, d) = G p: (G p)_ia = sum_K |K| / n (grad p)_a over the cells K of node i
    (fem.element_gradient)."""
    n = len(D) + 1
    out[:] = 0.0
    for c in range(cells.shape[0]):
        w = vol[c] / n
        for a in range(len(D)):
            g = 0.0
            for j in range(n):
                g += bary[c, j, 1 + a] * p[cells[c, j], 0]
            g *= w
            for i in range(n):
                out[cells[c, i], a] += g


@njit(cache=True, fastmath=True)
def pressure_rhs_apply(cells, vol, bary, tau, rho, u, p, pi, out, D):
    """out (n_local, 1) = -rho C u - S p + S_Pi pi, the right-hand side of stage V before its
    Dirichlet rows: sum over the cells K of node q of -rho |K| / n div u + tau |K| grad N_q .
    (mean_K(pi) - grad p) (fem.element_divergence, tau fem.element_laplace,
    fem.element_stab_projection)."""
    n = len(D) + 1
    out[:] = 0.0
    for c in range(cells.shape[0]):
        dv = 0.0
        for j in range(n):
            k = cells[c, j]
            for b in range(len(D)):
                dv += bary[c, j, 1 + b] * u[k, b]
        dv *= -rho * vol[c] / n
        for q in range(n):
            out[cells[c, q], 0] += dv
        w = tau[c] * vol[c]
        for b in range(len(D)):
            m = 0.0
            for j in range(n):
                k = cells[c, j]
                m += pi[k, b] / n - bary[c, j, 1 + b] * p[k, 0]
            m *= w
            for q in range(n):
                out[cells[c, q], 0] += bary[c, q, 1 + b] * m


class CellOperator:
    """A constant operator of fem.py applied cell by cell: `apply(*fields)` returns its product
    at the owned nodes, an (n_own, bs) view of a buffer reused by the next call; every field
    (n_local, bs) must have current ghost values (a Nodal field's array after its update)."""

    def __init__(self, mesh, bs, kernel, *consts):
        self.mesh, self.kernel, self.consts = mesh, kernel, consts
        self.D = DIM[mesh.dim]
        self.out = np.zeros((len(mesh.points), bs))

    def apply(self, *fields):
        m = self.mesh
        self.kernel(m.cells, m.area, m.bary, *self.consts, *fields, self.out, self.D)
        return self.out[:m.n_own_nodes]

    def mult(self, *fields, into):
        """into: a PETSc Vec of the owned dofs (interleaved), overwritten."""
        with into as arr:
            arr[:] = self.apply(*fields).ravel()


def viscous(mesh, mu):
    """K (fem.element_viscous): apply(u) with u (n_local, d)."""
    return CellOperator(mesh, mesh.dim, viscous_apply, float(mu))


def gradient(mesh):
    """G (fem.element_gradient): apply(p) with p (n_local, 1)."""
    return CellOperator(mesh, mesh.dim, gradient_apply)


def pressure_rhs(mesh, tau, rho):
    """-rho C u - S p + S_Pi Pi (stage V): apply(u, p, Pi), u and Pi (n_local, d), p (n_local, 1)."""
    return CellOperator(mesh, 1, pressure_rhs_apply, np.ascontiguousarray(tau, dtype=float),
                        float(rho))
