"""Element matrices against hand-computed values, and properties of the assembled operators."""
import os
import numpy as np
import pytest
from mpi4py import MPI

from pfem2mpi import fem
from pfem2mpi.mesh import GlobalMesh, Mesh, geometry, split

# the reference triangle (0,0), (1,0), (0,1): area 1/2, grad N = (-1,-1), (1,0), (0,1)
AREA = np.array([0.5])
GRAD = np.array([[[-1.0, -1.0], [1.0, 0.0], [0.0, 1.0]]])


def test_mass_reference_triangle():
    M = fem.element_mass(AREA)[0]
    assert np.allclose(M, np.array([[2, 1, 1], [1, 2, 1], [1, 1, 2]]) / 24)
    assert np.allclose(fem.element_lumped_mass(AREA)[0], [1 / 6] * 3)


def test_laplace_reference_triangle():
    L = fem.element_laplace(AREA, GRAD)[0]
    assert np.allclose(L, 0.5 * np.array([[2, -1, -1], [-1, 1, 0], [-1, 0, 1]]))


def test_viscous_reference_triangle_by_hand():
    K = fem.element_viscous(AREA, GRAD, 1.0)[0]
    d = lambda i, a: 2 * i + a  # noqa: E731
    # mu A [delta_ab grad Ni . grad Nj + dNi/dx_b dNj/dx_a]
    assert K[d(0, 0), d(0, 0)] == pytest.approx(1.5)    # 0.5 (2 + 1)
    assert K[d(0, 0), d(0, 1)] == pytest.approx(0.5)    # 0.5 (0 + 1)
    assert K[d(1, 0), d(1, 0)] == pytest.approx(1.0)    # 0.5 (1 + 1)
    assert K[d(1, 0), d(2, 1)] == pytest.approx(0.0)
    assert K[d(1, 1), d(2, 0)] == pytest.approx(0.5)    # 0.5 (0 + 1*1)
    assert K[d(2, 1), d(2, 1)] == pytest.approx(1.0)
    assert np.allclose(K, K.T)
    # rigid motions (translations and the rotation (-y, x)) have no viscous stress
    x = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    for u in ([1, 0], [0, 1]):
        assert np.allclose(K @ np.tile(u, 3), 0)
    assert np.allclose(K @ np.stack([-x[:, 1], x[:, 0]], 1).ravel(), 0)
    # a pure shear u = (y, x) has symmetric gradient [[0,1],[1,0]]: energy mu A 2 eps:eps = 2 * 0.5 * 2
    u = np.stack([x[:, 1], x[:, 0]], 1).ravel()
    assert u @ K @ u == pytest.approx(2.0)


def test_gradient_and_divergence_reference_triangle():
    G = fem.element_gradient(AREA, GRAD)[0]
    C = fem.element_divergence(AREA, GRAD)[0]
    assert G.shape == (6, 3) and C.shape == (3, 6)
    assert G[0, 1] == pytest.approx(1 / 6)      # int N_0 dN_1/dx = A/3 * 1
    assert G[5, 0] == pytest.approx(-1 / 6)     # int N_2 dN_0/dy
    # p = x: G p = int N_i (1, 0)
    p = np.array([0.0, 1.0, 0.0])
    assert np.allclose((G @ p).reshape(3, 2), [[1 / 6, 0]] * 3)
    # u = (x, y): div u = 2, C u = int 2 N_q = 2 A / 3
    u = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]).ravel()
    assert np.allclose(C @ u, 2 * 0.5 / 3)


def test_stab_projection_reference_triangle():
    S = fem.element_stab_projection(AREA, GRAD, np.array([2.0]))[0]
    # Pi = (1, 0) constant: int tau dN_q/dx = tau A dN_q/dx
    Pi = np.tile([1.0, 0.0], 3)
    assert np.allclose(S @ Pi, 2.0 * 0.5 * GRAD[0, :, 0])


def square_mesh(n=6):
    x, y = np.meshgrid(np.linspace(0, 1, n + 1), np.linspace(0, 1, n + 1))
    pts = np.stack([x.ravel(), y.ravel()], 1)
    cells = []
    for j in range(n):
        for i in range(n):
            a = j * (n + 1) + i
            cells += [[a, a + 1, a + n + 2], [a, a + n + 2, a + n + 1]]
    cells = np.array(cells)
    # boundary edges, one group
    from pfem2mpi.mesh import neighbours, EDGE
    nbr, _ = neighbours(cells, len(pts))
    c, k = np.nonzero(nbr < 0)
    bedges = cells[c[:, None], EDGE[k]]
    gm = GlobalMesh(pts, cells, bedges, np.zeros(len(bedges), dtype=np.int64), ["all"])
    return gm


def test_assembled_operators_serial():
    gm = square_mesh()
    m = geometry(Mesh(comm=MPI.COMM_SELF, **split(gm, 1)[0]))
    M = fem.assemble(m, lambda sl: fem.element_mass(m.area[sl]), 1, 1)
    L = fem.assemble(m, lambda sl: fem.element_laplace(m.area[sl], m.grad[sl]), 1, 1)
    one = M.createVecRight()
    one.set(1.0)
    r = M.createVecLeft()
    M.mult(one, r)
    assert r.sum() == pytest.approx(1.0)          # total area
    L.mult(one, r)
    assert np.abs(r.getArray()).max() < 1e-13      # constants in the kernel of L


def test_assembly_in_blocks_equals_assembly_at_once():
    """Block-wise assembly (7 cells a block) gives the matrix of one block, pattern included."""
    gm = square_mesh(4)
    m = geometry(Mesh(comm=MPI.COMM_SELF, **split(gm, 1)[0]))
    d = m.dim

    def visc(sl):
        return fem.element_viscous(m.area[sl], m.grad[sl], 0.3)
    wp, wi, wv = fem.assemble(m, visc, d, d, chunk=len(m.cells)).getValuesCSR()
    bp, bi, bv = fem.assemble(m, visc, d, d, chunk=7).getValuesCSR()
    assert len(m.cells) > 20 and len(wi) == len(bi)
    assert np.array_equal(wp, bp) and np.array_equal(wi, bi)
    assert np.abs(wv - bv).max() <= 1e-15 * np.abs(wv).max()
    # every element coupling is in the pattern: (d+1)^2 node pairs per cell, d^2 dofs each
    pairs = {(a, b) for c in m.cells for a in c for b in c}
    assert len(wi) == len(pairs) * d * d


def test_node_graph_by_hand():
    """Two triangles (0 1 2), (1 3 2) with nodes 0..2 owned: each owned node's neighbours,
    itself included, in increasing PETSc number (here gid = 3 - local id)."""
    cells = np.array([[0, 1, 2], [1, 3, 2]])
    gid = np.array([3, 2, 1, 0])
    ptr, nbr = fem.node_graph(cells, 3, gid)
    assert ptr.tolist() == [0, 3, 7, 11]
    assert nbr.tolist() == [2, 1, 0, 3, 2, 1, 0, 3, 2, 1, 0]


def test_elimination_keeps_symmetry_and_lifts():
    gm = square_mesh(3)
    m = geometry(Mesh(comm=MPI.COMM_SELF, **split(gm, 1)[0]))

    def lap(sl):
        return fem.element_laplace(m.area[sl], m.grad[sl])
    fixed = m.node_bnd > 0
    A, lift = fem.assemble(m, lap, 1, 1, fixed, fixed, lift=True)
    Ad = A.convert("dense").getDenseArray()
    assert np.allclose(Ad, Ad.T)
    assert np.allclose(np.diag(Ad)[fixed], 1.0)
    assert np.allclose(Ad[fixed][:, ~fixed], 0.0)
    full = fem.assemble(m, lap, 1, 1).convert("dense").getDenseArray()
    assert np.allclose(Ad[~fixed][:, ~fixed], full[~fixed][:, ~fixed])
    Ld = lift.convert("dense").getDenseArray()
    assert np.allclose(Ld[~fixed][:, fixed], full[~fixed][:, fixed])
    assert np.abs(Ld[fixed]).max() == 0.0 and np.abs(Ld[:, ~fixed]).max() == 0.0


def test_symmetric_storage_is_the_same_operator():
    """The SBAIJ upper blocks (symmetric=True) hold the AIJ matrix, with one velocity component
    fixed at some nodes (partly fixed blocks) and both at others."""
    gm = square_mesh(5)
    m = geometry(Mesh(comm=MPI.COMM_SELF, **split(gm, 1)[0]))
    d = m.dim

    def vel(sl):
        return (2.0 * fem.element_vector_mass(m.area[sl], d + 1, d)
                + 0.1 * fem.element_viscous(m.area[sl], m.grad[sl], 0.3))
    fixed = np.zeros(len(m.points) * d, bool)
    fixed[0::d] = m.points[:, 0] < 1e-12                # u at x = 0
    fixed[1::d] = m.points[:, 1] < 1e-12                # v at y = 0 (both at the corner)
    A = fem.assemble(m, vel, d, d, fixed, fixed)
    S = fem.assemble(m, vel, d, d, fixed, fixed, symmetric=True)
    assert S.getType().endswith("sbaij")
    x = A.createVecRight()
    x.setArray(np.random.default_rng(3).standard_normal(x.getLocalSize()))
    ya, ys = A.createVecLeft(), A.createVecLeft()
    A.mult(x, ya)
    S.mult(x, ys)
    assert np.abs(ya.getArray()).max() > 1e-3
    assert np.abs(ya.getArray() - ys.getArray()).max() <= 1e-14 * np.abs(ya.getArray()).max()
    assert np.array_equal(S.getDiagonal().getArray(), A.getDiagonal().getArray())
    Ad = A.convert("dense").getDenseArray()
    assert np.allclose(np.diag(Ad)[fixed], 1.0) and np.allclose(Ad[fixed][:, ~fixed], 0.0)


def test_direct_solver_is_cholesky_with_half_the_lu_factor():
    """The viscous system rho M + dt K with its Dirichlet dofs eliminated is symmetric positive
    definite; direct_solver factorises it by Cholesky (MUMPS LDL^T on one rank), which solves
    it as the LU does and stores one triangle of the factor."""
    from petsc4py import PETSc
    gm = square_mesh(12)
    m = geometry(Mesh(comm=MPI.COMM_SELF, **split(gm, 1)[0]))
    d = m.dim

    def vel(sl):
        return fem.element_vector_mass(m.area[sl], d + 1, d) + 0.01 * fem.element_viscous(
            m.area[sl], m.grad[sl], 0.5)
    fixed = np.repeat(m.node_bnd > 0, d)
    A = fem.assemble(m, vel, d, d, fixed, fixed)
    assert A.isSymmetric(1e-14 * A.norm(PETSc.NormType.INFINITY))
    b = A.createVecLeft()
    b.setArray(np.where(fixed, 0.0, np.sin(np.arange(len(fixed)))))
    x, nz = {}, {}
    for kind in ("cholesky", "lu"):
        if kind == "lu":
            PETSc.Options()["tv_pc_type"] = "lu"
        ksp = fem.direct_solver(MPI.COMM_SELF, A, "tv_")
        PETSc.Options().delValue("tv_pc_type")
        assert ksp.getPC().getType() == kind
        x[kind] = b.duplicate()
        ksp.solve(b, x[kind])
        nz[kind] = ksp.getPC().getFactorMatrix().getInfo()["nz_used"]
        ksp.destroy()
    assert len(fixed) > 300
    ref = np.abs(x["lu"].getArray()).max()
    assert ref > 1e-3
    assert np.abs(x["cholesky"].getArray() - x["lu"].getArray()).max() <= 1e-12 * ref
    assert nz["cholesky"] < 0.6 * nz["lu"]


@pytest.mark.parametrize("dim", [2, 3])
def test_symmetric_block_storage_equals_aij(dim, tmp_path):
    """fem.assemble(symmetric=True) (SBAIJ, d x d blocks on and above the diagonal) gives the
    AIJ matrix's products and diagonal, with Dirichlet dofs eliminated, in fewer stored entries."""
    if dim == 2:
        gm = square_mesh(8)
    else:
        from pfem2mpi.mesh import read_gmsh
        from test_tet import _box_mesh
        gm = read_gmsh(_box_mesh(tmp_path / "b.msh", size=0.2))
    m = geometry(Mesh(comm=MPI.COMM_SELF, **split(gm, 1)[0]))
    d, vol, grad = m.dim, m.area, m.grad
    fixed = np.zeros(len(m.points) * d, dtype=bool)
    fixed[d * np.flatnonzero(m.node_bnd != 0)[::2, None] + np.arange(d)] = True

    def vel(sl):
        return (1.3 * fem.element_vector_mass(vol[sl], d + 1, d)
                + 0.05 * fem.element_viscous(vol[sl], grad[sl], 0.37))
    # (one rank: node_range[0] = 0; the per-rank offset of the upper-triangle choice is
    # covered by test_mpi3d, whose 3D runs solve this system by CG on 1, 2 and 3 ranks)
    A = fem.assemble(m, vel, d, d, fixed, fixed)
    S = fem.assemble(m, vel, d, d, fixed, fixed, symmetric=True)
    assert S.getType() == "seqsbaij" and S.getBlockSize() == d
    # (0.62 and 0.68 of the entries on these small, boundary-heavy meshes; 0.55 on the 267k
    # tetrahedra of cases/dfg_3d1z.toml)
    assert S.getInfo()["nz_used"] < 0.7 * A.getInfo()["nz_used"]
    x = A.createVecRight()
    x.setArray(np.random.default_rng(5).standard_normal(len(fixed)))
    ya, ys = A.createVecLeft(), A.createVecLeft()
    A.mult(x, ya)
    S.mult(x, ys)
    assert np.abs(ya.getArray()).max() > 1e-3
    assert np.abs(ys.getArray() - ya.getArray()).max() <= 1e-13 * np.abs(ya.getArray()).max()
    assert np.array_equal(S.getDiagonal().getArray(), A.getDiagonal().getArray())
    A.destroy()
    S.destroy()


@pytest.mark.parametrize("dim", [2, 3])
def test_nodal_vorticity_of_a_rigid_rotation_in_blocks(dim, tmp_path):
    """xdmf.nodal_vorticity: V = omega x x (a rigid rotation about z) has the vorticity
    2 omega at every node; summed in blocks of 5 cells it is the same to the last bit."""
    from pfem2mpi import xdmf
    if dim == 2:
        gm = square_mesh(6)
    else:
        from pfem2mpi.mesh import read_gmsh
        from test_tet import _box_mesh
        gm = read_gmsh(_box_mesh(tmp_path / "b.msh", size=0.25))
    m = geometry(Mesh(comm=MPI.COMM_SELF, **split(gm, 1)[0]))
    x = m.points
    V = np.zeros((len(x), dim))
    V[:, 0], V[:, 1] = -0.7 * x[:, 1], 0.7 * x[:, 0]
    w = xdmf.nodal_vorticity(m, V)
    want = 1.4 if dim == 2 else np.array([0.0, 0.0, 1.4])
    assert np.abs(w - want).max() < 1e-12
    assert len(m.cells) > 10
    assert np.array_equal(xdmf.nodal_vorticity(m, V, chunk=5), w)


ASSEMBLY_ACROSS_RANKS = '''
import sys
import numpy as np
from mpi4py import MPI
sys.path.insert(0, sys.argv[1])
from pfem2mpi import fem
from pfem2mpi.mesh import Mesh, geometry, split
from test_fem import square_mesh

gm = square_mesh(9)
N = len(gm.points)
rng = np.random.default_rng(1)
fixed_mid = rng.random(2 * N) < 0.3          # by mesh dof (2 per node), some nodes partly fixed
x_mid = {1: rng.standard_normal(N), 2: rng.standard_normal(2 * N)}


def products(comm):
    m = geometry(Mesh(comm=comm, **split(gm, comm.size)[comm.rank]))
    own = m.n_own_nodes
    vfix = fixed_mid.reshape(N, 2)[m.node_mid].ravel()
    pfix = np.ascontiguousarray(vfix[::2])

    def vel(sl):
        return (2.0 * fem.element_vector_mass(m.area[sl], 3, 2)
                + 0.1 * fem.element_viscous(m.area[sl], m.grad[sl], 0.3))

    def lap(sl):
        return fem.element_laplace(m.area[sl], m.grad[sl])

    def grad(sl):
        return fem.element_gradient(m.area[sl], m.grad[sl])
    P, L = fem.assemble(m, lap, 1, 1, pfix, pfix, lift=True, chunk=11)
    mats = {"A": (fem.assemble(m, vel, 2, 2, vfix, vfix, chunk=11), 2, 2),
            "S": (fem.assemble(m, vel, 2, 2, vfix, vfix, symmetric=True, chunk=11), 2, 2),
            "P": (P, 1, 1), "L": (L, 1, 1), "G": (fem.assemble(m, grad, 2, 1, chunk=11), 2, 1)}
    out = {}
    for name, (M, rbs, cbs) in mats.items():
        x, y = M.createVecRight(), M.createVecLeft()
        x.setArray(x_mid[cbs].reshape(N, cbs)[m.node_mid[:own]].ravel())
        M.mult(x, y)
        got = np.zeros((N, rbs))
        got[m.node_mid[:own]] = y.getArray().reshape(own, rbs)
        out[name] = comm.allreduce(got)
        M.destroy()
    return out


comm = MPI.COMM_WORLD
par = products(comm)
if comm.rank == 0:
    ser = products(MPI.COMM_SELF)
    for k in par:
        print(k, float(np.abs(par[k] - ser[k]).max()), float(np.abs(ser[k]).max()))
'''


@pytest.mark.mpi
@pytest.mark.parametrize("n", [2, 3])
def test_assembly_across_ranks_equals_one_rank(tmp_path, n):
    """fem.assemble on 2 and 3 ranks (ghost nodes, the upper blocks chosen across ranks, a
    pressure lift, a rectangular G): the products with one vector equal the 1-rank matrices'."""
    import re
    from conftest import ROOT, mpirun
    script = tmp_path / "assembly.py"
    script.write_text(ASSEMBLY_ACROSS_RANKS)
    r = mpirun(n, [os.path.join(ROOT, "tests")], timeout=120, script=script)
    assert r.returncode == 0, r.stderr[-3000:]
    rows = re.findall(r"^(\w) (\S+) (\S+)$", r.stdout, re.M)
    assert sorted(k for k, _, _ in rows) == ["A", "G", "L", "P", "S"]
    for k, diff, scale in rows:
        assert float(scale) > 1e-3, k
        assert float(diff) <= 1e-13 * float(scale), (k, diff, scale)


def test_warmup_compiles_what_the_assembly_uses(tmp_path):
    """After _warmup.run(), the assembly of both constant systems as build_operators makes them
    (2D AIJ, 3D SBAIJ, the pressure with its lift; contiguous and strided masks) compiles no new
    signature of any fem kernel: no rank compiles inside the set-up."""
    from pfem2mpi import _warmup
    from pfem2mpi.mesh import read_gmsh
    from test_tet import _box_mesh
    _warmup.run(2)
    kernels = {k: getattr(fem, k) for k in dir(fem) if hasattr(getattr(fem, k), "signatures")}
    assert len(kernels) >= 9
    before = {k: len(f.signatures) for k, f in kernels.items()}
    for gm in (square_mesh(4), read_gmsh(_box_mesh(tmp_path / "b.msh", size=0.3))):
        m = geometry(Mesh(comm=MPI.COMM_SELF, **split(gm, 1)[0]))
        d = m.dim
        vfix = np.repeat(m.node_bnd > 0, d)

        def vel(sl):
            return fem.element_vector_mass(m.area[sl], d + 1, d)

        def lap(sl):
            return fem.element_laplace(m.area[sl], m.grad[sl])
        fem.assemble(m, vel, d, d, vfix, vfix, symmetric=(d == 3)).destroy()
        for M in fem.assemble(m, lap, 1, 1, vfix[::d], vfix[::d], lift=True):
            M.destroy()
    assert {k: len(f.signatures) for k, f in kernels.items()} == before
