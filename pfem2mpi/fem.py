"""P1 simplex element matrices (triangles and tetrahedra) and their assembly into preallocated
PETSc matrices.

Element matrices are computed for all local cells at once as (ncells, rows, cols) arrays from the
cell measures `vol` (area in 2D, volume in 3D) and the shape-function gradients `grad`
(ncells, d + 1, d); the dimension comes from `grad`.  Velocity degrees of freedom are
interleaved: dof d*i + a is component a of node i.

Each rank assembles only the rows it owns, from its local cells (owned and ghost): every cell
touching an owned node is local (see mesh.py), so no entries travel between ranks and the
exact non-zero pattern is known before the PETSc matrix is created.
"""
import numpy as np
import scipy.sparse as sp
from petsc4py import PETSc


# ---------------------------------------------------------------------------- element matrices
def element_mass(vol, n=3):
    """Consistent mass of the n = d + 1 vertex simplex: int N_i N_j = |K| (1 + delta_ij) / (n (n + 1))
    (A/12 (1 + delta_ij) on a triangle, V/20 (1 + delta_ij) on a tetrahedron)."""
    return vol[:, None, None] / (n * (n + 1)) * (np.ones((n, n)) + np.eye(n))


def element_lumped_mass(vol, n=3):
    """Row-sum lumped mass: |K| / n per vertex."""
    return np.repeat(vol[:, None] / n, n, axis=1)


def element_laplace(vol, grad):
    """int grad N_i . grad N_j."""
    return vol[:, None, None] * np.einsum("cia,cja->cij", grad, grad)


def element_viscous(vol, grad, mu):
    """Symmetric-gradient viscous matrix int mu grad(v) : (grad u + grad u^T), (n d) x (n d).

    Entry ((i,a),(j,b)) = mu |K| [delta_ab grad N_i . grad N_j + dN_i/dx_b dN_j/dx_a].
    """
    nc, n, d = grad.shape
    lap = np.einsum("cia,cja->cij", grad, grad)
    k = np.zeros((nc, n, d, n, d))
    for a in range(d):
        k[:, :, a, :, a] += lap
    k += np.einsum("cib,cja->ciajb", grad, grad)
    return (mu * vol)[:, None, None] * k.reshape(nc, n * d, n * d)


def element_vector_mass(vol, n, d):
    """The consistent mass of each of the d velocity components, (n d) x (n d) (interleaved)."""
    md = np.zeros((len(vol), n * d, n * d))
    for a in range(d):
        md[:, a::d, a::d] = element_mass(vol, n)
    return md


def element_gradient(vol, grad):
    """G: ((i,a), j) = int N_i dN_j/dx_a = |K|/n dN_j/dx_a   ((n d) x n; G p is the nodal force of
    grad p)."""
    nc, n, d = grad.shape
    g = np.broadcast_to((vol[:, None, None] / n * grad.transpose(0, 2, 1))[:, None], (nc, n, d, n))
    return g.reshape(nc, n * d, n).copy()


def element_divergence(vol, grad):
    """C: (q, (j,b)) = int N_q dN_j/dx_b = |K|/n dN_j/dx_b   (n x (n d); C u is the weak divergence)."""
    nc, n, d = grad.shape
    dv = (vol[:, None] / n)[:, :, None] * grad.reshape(nc, 1, n * d)
    return np.broadcast_to(dv, (nc, n, n * d)).copy()


def element_stab_projection(vol, grad, tau):
    """int tau dN_q/dx_b N_j  ((q, (j,b)), n x (n d)): tests a nodal vector field Pi with grad q."""
    nc, n, d = grad.shape
    s = (tau * vol / n)[:, None, None, None] * grad[:, :, None, :]   # (c, q, j, b)
    return np.broadcast_to(s, (nc, n, n, d)).reshape(nc, n, n * d).copy()


def stabilisation_tau(h, nu, dt):
    """Pressure-stabilisation time scale tau = (1/dt + 4 nu / h^2)^-1, constant in time.

    No convective part: the particles carry convection (as in Kratos' PFEM2 application).
    """
    return 1.0 / (1.0 / dt + 4.0 * nu / h ** 2)


# ---------------------------------------------------------------------------------- assembly
def local_dofs(cells, bs):
    """(ncells, (d + 1) bs) local dof indices of each cell."""
    return (cells[:, :, None] * bs + np.arange(bs)).reshape(len(cells), -1)


# Cells per block of element matrices.  Assembling all local cells at once held (cells x (n d)^2)
# element values plus their int64 row and column indices several times over: in 3D (144 values
# per tetrahedron of the viscous system, about 23 tetrahedra per node) that was most of a run's
# peak memory (about 90 KB per node).  In blocks, only one block's triplets are alive.
ASSEMBLY_CHUNK = 16_384


def assemble(mesh, element, rbs, cbs, chunk=ASSEMBLY_CHUNK):
    """The owned rows of the operator whose element matrices `element(sl)` gives for the cells
    mesh.cells[sl] ((cells, (d + 1) rbs, (d + 1) cbs) arrays), summed block by block of `chunk`
    cells.  Returns an Assembled (local row dofs x local column dofs)."""
    nrows, ncols = mesh.n_own_nodes * rbs, len(mesh.points) * cbs
    blocks = []
    for lo in range(0, len(mesh.cells), chunk):
        sl = slice(lo, min(lo + chunk, len(mesh.cells)))
        emat = element(sl)
        r = local_dofs(mesh.cells[sl], rbs)
        c = local_dofs(mesh.cells[sl], cbs)
        R = np.broadcast_to(r[:, :, None], emat.shape).ravel()
        C = np.broadcast_to(c[:, None, :], emat.shape).ravel()
        keep = R < nrows
        # summed within the block (zeros kept: the pattern is every element coupling)
        b = sp.coo_matrix((emat.ravel()[keep], (R[keep], C[keep])), shape=(nrows, ncols)).tocsr()
        blocks.append(b.tocoo())
        del emat, R, C, keep, b
    rows = np.concatenate([b.row for b in blocks]) if blocks else np.zeros(0, np.int32)
    cols = np.concatenate([b.col for b in blocks]) if blocks else np.zeros(0, np.int32)
    vals = np.concatenate([b.data for b in blocks]) if blocks else np.zeros(0)
    del blocks
    csr = sp.csr_matrix((vals, (rows, cols)), shape=(nrows, ncols))
    csr.sum_duplicates()
    return Assembled(mesh, csr, rbs, cbs)


class Assembled:
    """The owned rows of an assembled operator: a scipy CSR matrix in local row / local column
    dof numbers (every coupling of the local cells kept, zeros included)."""

    def __init__(self, mesh, csr, rbs, cbs):
        self.mesh, self.csr, self.rbs, self.cbs = mesh, csr, rbs, cbs

    def eliminate(self, fixed_rows, fixed_cols, lift=True):
        """Split for Dirichlet conditions given as boolean masks over local dofs.

        Returns (A, lift): A has the fixed rows and columns removed and 1 on their diagonal;
        lift holds the free-row, fixed-column entries, so that A x = b - lift x_fixed (None
        when lift=False: not built).
        """
        coo = self.csr.tocoo()
        fr, fc = fixed_rows[coo.row], fixed_cols[coo.col]
        n_own = self.mesh.n_own_nodes * self.rbs
        diag = np.flatnonzero(fixed_rows[:n_own])

        def part(mask, extra=()):
            r, c, v = coo.row[mask], coo.col[mask], coo.data[mask]
            if len(extra):
                r, c, v = (np.concatenate([r, extra]), np.concatenate([c, extra]),
                           np.concatenate([v, np.ones(len(extra))]))
            csr = sp.csr_matrix((v, (r, c)), shape=self.csr.shape)
            csr.sum_duplicates()
            return Assembled(self.mesh, csr, self.rbs, self.cbs)
        return part(~fr & ~fc, diag), (part(~fr & fc) if lift else None)

    def petsc(self, comm, symmetric=False):
        """A preallocated, assembled PETSc matrix in the global (PETSc) numbering: AIJ, or for a
        symmetric operator (symmetric=True) SBAIJ, the blocks of d x d (the node's velocity
        components; 1 x 1 for a scalar) on and above the diagonal: the viscous system of 3D,
        135 stored entries per node in AIJ, keeps 2.6 times fewer bytes and multiplies as fast
        (README, Performance: memory)."""
        m = self.mesh
        gcol = (m.node_gid[:, None] * self.cbs + np.arange(self.cbs)).ravel()
        nr, nc = m.n_own_nodes * self.rbs, m.n_own_nodes * self.cbs
        size = ((nr, m.n_nodes * self.rbs), (nc, m.n_nodes * self.cbs))
        coo = self.csr.tocoo()
        row, col, val = coo.row, gcol[coo.col], coo.data
        del coo
        if symmetric:
            bs = self.rbs
            assert bs == self.cbs
            upper = col // bs >= row // bs + m.node_range[0]
            row, col, val = row[upper], col[upper], val[upper]
        csr = sp.csr_matrix((val, (row, col)), shape=(nr, m.n_nodes * self.cbs))
        del row, col, val
        csr.sum_duplicates()
        csr.sort_indices()
        if symmetric:
            b = csr.tobsr(blocksize=(bs, bs))
            del csr
            b.sort_indices()
            A = PETSc.Mat().createSBAIJ(size=size, bsize=bs, csr=(b.indptr.astype(PETSc.IntType),
                                        b.indices.astype(PETSc.IntType), b.data.ravel()), comm=comm)
        else:
            A = PETSc.Mat().createAIJ(size=size, csr=(csr.indptr.astype(PETSc.IntType),
                                      csr.indices.astype(PETSc.IntType), csr.data), comm=comm)
        A.assemble()
        return A


REDUNDANT_MAX_ROWS = 100_000


def direct_solver(comm, A, prefix, redundant_max_rows=REDUNDANT_MAX_ROWS):
    """A KSP that factorises the symmetric positive definite A once, by Cholesky (the two
    constant systems are SPD by construction: symmetric element matrices, Dirichlet rows and
    columns eliminated together); `-<prefix>...` options (or solver.petsc_options) override.

    Default (unless -<prefix>pc_type or -<prefix>pc_factor_mat_solver_type is given): on one
    rank, or for a matrix of more than `redundant_max_rows` rows, MUMPS's parallel LDL^T; on
    several ranks and a smaller matrix, every rank factorises the whole matrix with PETSc's own
    Cholesky in nested-dissection order (PCREDUNDANT): the triangular solves of each step then
    need no communication but one gather and scatter of the vector, which on 2 ranks made the
    pressure solve 2-4 times faster than MUMPS's distributed solve (DFG 2D-2, 12k rows; Re 1000
    cylinder, 46k rows).  Cholesky stores one triangle: half the memory of the LU factor used
    until 2026-12-18, at the same solve cost (README, Performance).  Memory: each rank of the
    redundant solve holds the whole factor.
    """
    A.setOption(PETSc.Mat.Option.SPD, True)
    ksp = PETSc.KSP().create(comm)
    ksp.setOptionsPrefix(prefix)
    ksp.setOperators(A)
    ksp.setType("preonly")
    pc = ksp.getPC()
    opts = PETSc.Options()
    chosen = opts.hasName(prefix + "pc_type") or opts.hasName(prefix + "pc_factor_mat_solver_type")
    if comm.size > 1 and A.getSize()[0] <= redundant_max_rows and not chosen:
        pc.setType("redundant")
        for key, value in (("redundant_pc_type", "cholesky"),
                           ("redundant_pc_factor_mat_ordering_type", "nd")):
            if not opts.hasName(prefix + key):
                opts[prefix + key] = value
    else:
        pc.setType("cholesky")
        pc.setFactorSolverType("mumps")
    ksp.setFromOptions()
    ksp.setUp()
    return ksp


# Above these sizes (global rows) the constant system is solved iteratively, with a
# preconditioner built once per run; below, factorised once (direct_solver).  Measured with
# jobs/bench_solvers.py (README, Performance: "Which solver"), 2 ranks, DFG 3D-1Z pressure:
# 9.5k rows: LU 1.9 s set-up + 0.004 s a solve, CG + GAMG 1.2 s + 0.011 s (19 iterations);
# 19.6k: LU 9.0 s + 0.015 s and +150 MB a rank, GAMG 2.5 s + 0.024 s; 47.7k: LU 47 s +
# 0.057 s and +600 MB a rank, GAMG 6.2 s + 0.059 s (BoomerAMG: 0.30 s a solve).  So in 3D
# LU pays up to about 15k rows over a run of a few hundred steps, and never in memory.
DIRECT_MAX_ROWS = {"vel_": {2: None, 3: 0}, "p_": {2: None, 3: 15_000}}
ITERATIVE = {"vel_": {"ksp_type": "cg", "pc_type": "jacobi", "ksp_rtol": 1e-10},
             "p_": {"ksp_type": "cg", "pc_type": "gamg", "ksp_rtol": 1e-10}}


def default_iterative(prefix, dim, rows):
    """Whether constant_solver gives the system of `rows` global rows the ITERATIVE choice: above
    DIRECT_MAX_ROWS[prefix][dim] rows and no -<prefix> solver option (or solver.petsc_options
    entry) chosen."""
    opts = PETSc.Options()
    limit = DIRECT_MAX_ROWS[prefix][dim]
    chosen = any(opts.hasName(prefix + k) for k in ("ksp_type", "pc_type", "pc_factor_mat_solver_type"))
    return not chosen and limit is not None and rows > limit


def constant_solver(comm, A, prefix, dim):
    """The solver of a constant system: direct_solver up to DIRECT_MAX_ROWS[prefix][dim] rows, else
    the ITERATIVE choice (the mass-dominated viscous system: CG + Jacobi; the pressure: CG with
    PETSc's smoothed-aggregation GAMG), set up once.  Options given with -<prefix>... or solver.petsc_options
    always win."""
    opts = PETSc.Options()
    if not default_iterative(prefix, dim, A.getSize()[0]):
        return direct_solver(comm, A, prefix)
    added = [prefix + k for k in ITERATIVE[prefix] if not opts.hasName(prefix + k)]
    for k in added:
        opts[k] = ITERATIVE[prefix][k[len(prefix):]]
    ksp = PETSc.KSP().create(comm)
    ksp.setOptionsPrefix(prefix)
    ksp.setOperators(A)
    ksp.setFromOptions()
    ksp.setUp()
    for k in added:     # the choice is this solver's: later calls must not see it as the user's
        opts.delValue(k)
    return ksp
