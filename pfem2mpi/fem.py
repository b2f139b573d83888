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
from numba import njit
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
# Cells per block of element matrices: only one block's element values are alive at a time (the
# 3D viscous system has 144 values per tetrahedron, about 23 tetrahedra per node).
ASSEMBLY_CHUNK = 4096


def assemble(mesh, element, rbs, cbs, fixed_rows=None, fixed_cols=None, lift=False,
             symmetric=False, chunk=ASSEMBLY_CHUNK):
    """The owned rows of the operator whose element matrices `element(sl)` gives for the cells
    mesh.cells[sl] ((cells, (d + 1) rbs, (d + 1) cbs) arrays), as a PETSc matrix (mesh.comm,
    global numbering), added straight into its final compressed rows: the pattern is every
    element coupling (zeros kept) from the node graph (node_graph), the values summed cell by
    cell, block by block of `chunk` cells (no triplets, no scipy copies: the set-up's peak was
    the assembly's, about 190 MB a rank above its result on DFG 3D-1Z).

    Dirichlet conditions (boolean masks over local row / column dofs; None: none fixed): the
    fixed rows and columns are left out and, for a square operator, the fixed own rows get 1 on
    their diagonal, so that A x = b - L x_fixed; with lift=True also L, the free rows and fixed
    columns, and (A, L) is returned.  symmetric=True stores a square operator as SBAIJ, its
    d x d blocks (the node's components) on and above the diagonal: the viscous system of 3D,
    135 stored entries per node in AIJ, keeps 2.6 times fewer bytes and multiplies as fast
    (README, Performance: memory)."""
    nl = len(mesh.points)
    frow = _mask(fixed_rows, nl * rbs, "fixed_rows")
    fcol = _mask(fixed_cols, nl * cbs, "fixed_cols")
    if rbs != cbs and fixed_rows is not None and frow.any():
        raise ValueError("assemble: fixed rows of a rectangular operator (no diagonal to keep)")
    if symmetric and (rbs != cbs or lift or not np.array_equal(frow, fcol)):
        raise ValueError("assemble: symmetric storage needs a square operator, the same row and "
                         "column masks and no lift")
    gid = mesh.node_gid.astype(np.int64, copy=False)
    gptr, gnbr = node_graph(mesh.cells, mesh.n_own_nodes, gid)
    size = ((mesh.n_own_nodes * rbs, mesh.n_nodes * rbs), (mesh.n_own_nodes * cbs, mesh.n_nodes * cbs))

    def blocks():                       # the element matrices, chunk by chunk
        for lo in range(0, len(mesh.cells), chunk):
            sl = slice(lo, min(lo + chunk, len(mesh.cells)))
            emat = np.ascontiguousarray(element(sl), dtype=np.float64)
            n = mesh.cells.shape[1]
            if emat.shape != (sl.stop - lo, n * rbs, n * cbs):
                raise ValueError(f"assemble: element matrices {emat.shape}, expected "
                                 f"{(sl.stop - lo, n * rbs, n * cbs)}")
            yield mesh.cells[sl], emat
    if symmetric:
        return _assemble_sbaij(mesh, blocks(), rbs, gid, gptr, gnbr, frow, size)
    return _assemble_aij(mesh, blocks(), rbs, cbs, gid, gptr, gnbr, frow, fcol, size, lift)


def _mask(mask, n, name):
    if mask is None:
        return np.zeros(n, dtype=bool)
    mask = np.ascontiguousarray(mask, dtype=bool)
    if mask.shape != (n,):
        raise ValueError(f"assemble: {name} of shape {mask.shape}, expected ({n},)")
    return mask


def _aij(comm, size, ptr, idx, data):
    M = PETSc.Mat().createAIJ(size=size, comm=comm, csr=(
        ptr.astype(PETSc.IntType, copy=False), idx.astype(PETSc.IntType, copy=False), data))
    M.assemble()
    return M


def _assemble_aij(mesh, blocks, rbs, cbs, gid, gptr, gnbr, frow, fcol, size, lift):
    n_own = mesh.n_own_nodes
    ptr, idx = _point_pattern(gptr, gnbr, gid, n_own, rbs, cbs, frow, fcol, False)
    if lift:
        lptr, lidx = _point_pattern(gptr, gnbr, gid, n_own, rbs, cbs, frow, fcol, True)
    else:
        lptr, lidx = np.zeros(1, PETSc.IntType), np.zeros(0, PETSc.IntType)
    data, ldata = np.zeros(len(idx)), np.zeros(len(lidx))
    for cells, emat in blocks:
        _add_points(cells, emat, n_own, rbs, cbs, gid, frow, fcol, ptr, idx, data, lift, lptr,
                    lidx, ldata)
    if rbs == cbs:
        _unit_diagonal(n_own, rbs, gid, frow, ptr, idx, data)
    A = _aij(mesh.comm, size, ptr, idx, data)
    return (A, _aij(mesh.comm, size, lptr, lidx, ldata)) if lift else A


def _assemble_sbaij(mesh, blocks, bs, gid, gptr, gnbr, fixed, size):
    n_own = mesh.n_own_nodes
    ptr, idx = _block_pattern(gptr, gnbr, gid, n_own, bs, fixed, fixed)
    data = np.zeros((len(idx), bs, bs))
    for cells, emat in blocks:
        _add_blocks(cells, emat, n_own, bs, gid, fixed, fixed, ptr, idx, data)
    _unit_diagonal_blocks(n_own, bs, gid, fixed, ptr, idx, data)
    A = PETSc.Mat().createSBAIJ(size=size, bsize=bs, comm=mesh.comm,
                                csr=(ptr.astype(PETSc.IntType, copy=False),
                                     idx.astype(PETSc.IntType, copy=False), data.reshape(-1)))
    A.assemble()
    return A


def node_graph(cells, n_own, gid):
    """For every owned node i (local ids 0 .. n_own - 1), the local nodes sharing a cell with it,
    itself included, in increasing PETSc number gid: (ptr (n_own + 1,), nbr) in compressed rows."""
    inc_ptr, inc = _incidence(cells, n_own)
    ptr = np.zeros(n_own + 1, np.int64)
    _node_rows(cells, inc_ptr, inc, gid, ptr, np.zeros(0, np.int64), False)
    np.cumsum(ptr, out=ptr)
    nbr = np.empty(ptr[-1], np.int64)
    _node_rows(cells, inc_ptr, inc, gid, ptr, nbr, True)
    return ptr, nbr


@njit(cache=True, fastmath=False)
def _incidence(cells, n_own):
    """The cells at each owned node, compressed rows."""
    ptr = np.zeros(n_own + 1, np.int64)
    for c in range(cells.shape[0]):
        for k in range(cells.shape[1]):
            if cells[c, k] < n_own:
                ptr[cells[c, k] + 1] += 1
    for i in range(n_own):
        ptr[i + 1] += ptr[i]
    inc = np.empty(ptr[n_own], np.int64)
    fill = ptr[:-1].copy()
    for c in range(cells.shape[0]):
        for k in range(cells.shape[1]):
            i = cells[c, k]
            if i < n_own:
                inc[fill[i]] = c
                fill[i] += 1
    return ptr, inc


@njit(cache=True, fastmath=False)
def _node_rows(cells, inc_ptr, inc, gid, ptr, nbr, write):
    """Count (write=False: ptr[i + 1] = count) or write (ptr the row starts) the distinct
    neighbours of each owned node, sorted by gid (insertion sort of the row's few entries)."""
    n = cells.shape[1]
    n_own = len(inc_ptr) - 1
    most = 0
    for i in range(n_own):
        most = max(most, inc_ptr[i + 1] - inc_ptr[i])
    row = np.empty(most * n, np.int64)
    for i in range(n_own):
        m = 0
        for q in range(inc_ptr[i], inc_ptr[i + 1]):
            for k in range(n):
                j = cells[inc[q], k]
                # insert j by gid unless present
                pos = m
                while pos > 0 and gid[row[pos - 1]] > gid[j]:
                    pos -= 1
                if pos > 0 and row[pos - 1] == j:
                    continue
                for t in range(m, pos, -1):
                    row[t] = row[t - 1]
                row[pos] = j
                m += 1
        if write:
            nbr[ptr[i]:ptr[i] + m] = row[:m]
        else:
            ptr[i + 1] = m


@njit(cache=True, fastmath=False)
def _point_pattern(gptr, gnbr, gid, n_own, rbs, cbs, frow, fcol, lift):
    """Compressed rows of the owned dofs, columns in global dof numbers (increasing), in PETSc's
    32-bit indices: the free rows' free columns and the fixed rows' diagonal (lift=False), or
    the free rows' fixed columns (lift=True).  Counted in a first pass, written in a second."""
    ptr = np.zeros(n_own * rbs + 1, np.int32)
    for write in range(2):
        if write:
            for r in range(n_own * rbs):
                ptr[r + 1] += ptr[r]
            idx = np.empty(ptr[-1], np.int32)
        else:
            idx = np.empty(0, np.int32)
        for i in range(n_own):
            for a in range(rbs):
                r = i * rbs + a
                m = 0
                if frow[r]:
                    if not lift and rbs == cbs:
                        if write:
                            idx[ptr[r]] = gid[i] * cbs + a
                        m = 1
                else:
                    for q in range(gptr[i], gptr[i + 1]):
                        j = gnbr[q]
                        for b in range(cbs):
                            if fcol[j * cbs + b] == lift:
                                if write:
                                    idx[ptr[r] + m] = gid[j] * cbs + b
                                m += 1
                if not write:
                    ptr[r + 1] = m
    return ptr, idx


@njit(cache=True, fastmath=False)
def _find(idx, lo, hi, col):
    """Position of col in the increasing idx[lo:hi]; an error if it is not there (the pattern
    and the adding kernels must agree)."""
    if hi <= lo:
        raise IndexError("assemble: an entry outside the pattern (empty row)")
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if idx[mid] > col:
            hi = mid
        else:
            lo = mid
    if idx[lo] != col:
        raise IndexError("assemble: an entry outside the pattern")
    return lo


@njit(cache=True, fastmath=False)
def _add_points(cells, emat, n_own, rbs, cbs, gid, frow, fcol, ptr, idx, data, lift, lptr, lidx,
                ldata):
    """Add the element matrices emat of `cells` into the values of the free rows: the free
    columns into data (pattern ptr, idx), the fixed ones into ldata (the lift) if lift."""
    n = cells.shape[1]
    for c in range(cells.shape[0]):
        for vi in range(n):
            i = cells[c, vi]
            if i >= n_own:
                continue
            for a in range(rbs):
                r = i * rbs + a
                if frow[r]:
                    continue
                for vj in range(n):
                    j = cells[c, vj]
                    for b in range(cbs):
                        col = gid[j] * cbs + b
                        e = emat[c, vi * rbs + a, vj * cbs + b]
                        if not fcol[j * cbs + b]:
                            data[_find(idx, ptr[r], ptr[r + 1], col)] += e
                        elif lift:
                            ldata[_find(lidx, lptr[r], lptr[r + 1], col)] += e


@njit(cache=True, fastmath=False)
def _unit_diagonal(n_own, bs, gid, frow, ptr, idx, data):
    """1 on the diagonal of the fixed own rows."""
    for r in range(n_own * bs):
        if frow[r]:
            data[_find(idx, ptr[r], ptr[r + 1], gid[r // bs] * bs + r % bs)] = 1.0


@njit(cache=True, fastmath=False)
def _block_pattern(gptr, gnbr, gid, n_own, bs, frow, fcol):
    """Compressed block rows of the owned nodes, block columns (global node numbers,
    increasing) on and above the diagonal: the diagonal block and every block with a free row
    and a free column."""
    ptr = np.zeros(n_own + 1, np.int32)
    for write in range(2):
        if write:
            for i in range(n_own):
                ptr[i + 1] += ptr[i]
            idx = np.empty(ptr[-1], np.int32)
        else:
            idx = np.empty(0, np.int32)
        for i in range(n_own):
            m = 0
            for q in range(gptr[i], gptr[i + 1]):
                j = gnbr[q]
                if gid[j] < gid[i]:
                    continue
                keep = j == i
                for a in range(bs):
                    for b in range(bs):
                        if not frow[i * bs + a] and not fcol[j * bs + b]:
                            keep = True
                if keep:
                    if write:
                        idx[ptr[i] + m] = gid[j]
                    m += 1
            if not write:
                ptr[i + 1] = m
    return ptr, idx


@njit(cache=True, fastmath=False)
def _add_blocks(cells, emat, n_own, bs, gid, frow, fcol, ptr, idx, data):
    """Add the element matrices emat of `cells` into the upper blocks (data (blocks, bs, bs)),
    leaving the fixed rows and columns at zero."""
    n = cells.shape[1]
    for c in range(cells.shape[0]):
        for vi in range(n):
            i = cells[c, vi]
            if i >= n_own:
                continue
            for vj in range(n):
                j = cells[c, vj]
                if gid[j] < gid[i]:
                    continue
                pos = -1
                for a in range(bs):
                    if frow[i * bs + a]:
                        continue
                    for b in range(bs):
                        if not fcol[j * bs + b]:
                            if pos < 0:
                                pos = _find(idx, ptr[i], ptr[i + 1], gid[j])
                            data[pos, a, b] += emat[c, vi * bs + a, vj * bs + b]


@njit(cache=True, fastmath=False)
def _unit_diagonal_blocks(n_own, bs, gid, frow, ptr, idx, data):
    """1 on the diagonal of the fixed dofs of the owned nodes' diagonal blocks."""
    for i in range(n_own):
        pos = _find(idx, ptr[i], ptr[i + 1], gid[i])
        for a in range(bs):
            if frow[i * bs + a]:
                data[pos, a, a] = 1.0


REDUNDANT_MAX_ROWS = 100_000


def redundant(ranks, rows, redundant_max_rows=REDUNDANT_MAX_ROWS):
    """Whether direct_solver's default gives every rank the whole factor (PCREDUNDANT)."""
    return ranks > 1 and rows <= redundant_max_rows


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
    if redundant(comm.size, A.getSize()[0], redundant_max_rows) and not chosen:
        pc.setType("redundant")
        for key, value in (("redundant_pc_type", "cholesky"),
                           ("redundant_pc_factor_mat_ordering_type", "nd")):
            if not opts.hasName(prefix + key):
                opts[prefix + key] = value
    else:
        pc.setType("cholesky")
        pc.setFactorSolverType("mumps")
    from_options(ksp, prefix)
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


def apply_options(options):
    """The case's solver.petsc_options into PETSc's options database, the command line's
    options (already there) winning."""
    opts = PETSc.Options()
    for k, v in options.items():
        if not opts.hasName(k.lstrip("-")):
            opts.setValue(k.lstrip("-"), v)


SOLVER_KEYS = ("ksp_type", "pc_type", "pc_factor_mat_solver_type")


def describe_solver(prefix, dim, rows, ranks, factorise="auto", options=None):
    """The solver constant_solver gives a system of `rows` global rows on `ranks` ranks, in
    words (`pfem2mpi check`): options, the case's solver.petsc_options, are read, not put in
    PETSc's database (whose command-line options win over them, as in a run)."""
    opts = PETSc.Options()
    case = {k.lstrip("-"): v for k, v in (options or {}).items()}

    def given(k):
        name = prefix + k
        return opts.getString(name) if opts.hasName(name) else case.get(name)
    chosen = [f"-{prefix}{k} {given(k)}" for k in SOLVER_KEYS if given(k) is not None]
    if chosen:
        return "as the PETSc options give it (" + ", ".join(chosen) + ")"
    if default_iterative(prefix, dim, rows, factorise):
        it = ITERATIVE[prefix]
        rtol = float(given("ksp_rtol") if given("ksp_rtol") is not None else it["ksp_rtol"])
        return (f"CG + {it['pc_type'].upper()} (rtol {rtol:g}), the preconditioner built "
                "once" + (", the upper d x d blocks stored" if prefix == "vel_" else ""))
    if redundant(ranks, rows):
        return "Cholesky, factorised once, the whole factor on every rank"
    return "Cholesky (MUMPS), factorised once" + (", distributed over the ranks" if ranks > 1 else "")


def default_iterative(prefix, dim, rows, factorise="auto"):
    """Whether constant_solver gives the system of `rows` global rows the ITERATIVE choice: no
    -<prefix> solver option (or solver.petsc_options entry) chosen, and above
    DIRECT_MAX_ROWS[prefix][dim] rows (solver.factorise = "auto") or at any size ("never": the
    least memory, no factor)."""
    opts = PETSc.Options()
    limit = 0 if factorise == "never" else DIRECT_MAX_ROWS[prefix][dim]
    chosen = any(opts.hasName(prefix + k) for k in SOLVER_KEYS)
    return not chosen and limit is not None and rows > limit


def from_options(ksp, prefix):
    """ksp.setFromOptions(); a PETSc error there (a -<prefix> option or solver.petsc_options entry
    PETSc refuses: the same options, so the same error, on every rank) is a RunError naming it.
    (Errors of the set-up itself, a factorisation's, may be one rank's: those abort the job.)"""
    from .parallel import RunError
    try:
        ksp.setFromOptions()
    except PETSc.Error as e:
        lines = [ln.split("] ", 1)[-1].strip() for ln in str(e).splitlines() if ln.strip()]
        reason = next((ln for ln in reversed(lines) if not ln.startswith("error code")), lines[-1])
        raise RunError(f"the {'viscous' if prefix == 'vel_' else 'pressure'} solver ({prefix}) "
                       f"cannot be set up: {reason} (PETSc error {e.ierr}); check the "
                       f"-{prefix}... options and solver.petsc_options") from None


def constant_solver(comm, A, prefix, dim, factorise="auto"):
    """The solver of a constant system: direct_solver up to DIRECT_MAX_ROWS[prefix][dim] rows
    (factorise = "auto"; "never": no size), else the ITERATIVE choice (the mass-dominated viscous
    system: CG + Jacobi; the pressure: CG with PETSc's smoothed-aggregation GAMG), set up once.
    Options given with -<prefix>... or solver.petsc_options always win."""
    opts = PETSc.Options()
    if not default_iterative(prefix, dim, A.getSize()[0], factorise):
        return direct_solver(comm, A, prefix)
    added = [prefix + k for k in ITERATIVE[prefix] if not opts.hasName(prefix + k)]
    for k in added:
        opts[k] = ITERATIVE[prefix][k[len(prefix):]]
    ksp = PETSc.KSP().create(comm)
    ksp.setOptionsPrefix(prefix)
    ksp.setOperators(A)
    from_options(ksp, prefix)
    ksp.setUp()
    for k in added:     # the choice is this solver's: later calls must not see it as the user's
        opts.delValue(k)
    return ksp
