"""cellops: the operators applied cell by cell equal the assembled matrices (fem.py) on the owned
rows of every part of a partition, in 2D and 3D."""
import numpy as np
import pytest
from mpi4py import MPI
from petsc4py import PETSc

from pfem2mpi import cellops, fem
from pfem2mpi.mesh import metis_partition, read_gmsh, split

from conftest import local_meshes
from test_fem import square_mesh
from test_tet import _box_mesh


def _product(whole, element, rbs, cbs, u_mid):
    """The assembled matrix of `element` times u (by mesh node id), by mesh node id."""
    A = fem.assemble(whole, element, rbs, cbs)
    x = A.createVecRight()
    x.setArray(u_mid[whole.node_mid].ravel())          # one part: local order = PETSc order
    y = A.createVecLeft()
    A.mult(x, y)
    out = np.empty((len(u_mid), rbs))
    out[whole.node_mid] = y.getArray().reshape(-1, rbs)
    A.destroy()
    return out


def _check(gm, nparts=3):
    (whole,) = local_meshes(gm, 1)
    d, mu = whole.dim, 0.37
    vol, grad = whole.area, whole.grad
    rng = np.random.default_rng(7)
    u = rng.standard_normal((len(gm.points), d))          # by mesh node id
    p = rng.standard_normal((len(gm.points), 1))
    pi = rng.standard_normal((len(gm.points), d))
    tau_mid = rng.uniform(0.5, 2.0, len(gm.cells))        # by mesh cell id
    tau = tau_mid[whole.cell_gid]
    want = {
        "viscous": _product(whole, lambda sl: fem.element_viscous(vol[sl], grad[sl], mu), d, d, u),
        "gradient": _product(whole, lambda sl: fem.element_gradient(vol[sl], grad[sl]), d, 1, p),
        "pressure_rhs": (
            -1.7 * _product(whole, lambda sl: fem.element_divergence(vol[sl], grad[sl]), 1, d, u)
            + _product(whole, lambda sl: fem.element_stab_projection(vol[sl], grad[sl], tau[sl]), 1, d, pi)
            - _product(whole, lambda sl: tau[sl, None, None] * fem.element_laplace(vol[sl], grad[sl]),
                       1, 1, p)),
    }
    for name, ref in want.items():
        assert np.abs(ref).max() > 1e-3, name   # not annihilated (G and C scale with |K| / h)
    part = metis_partition(gm.cells, len(gm.points), nparts)
    from pfem2mpi.mesh import Mesh, geometry
    for loc in split(gm, nparts, part):
        m = geometry(Mesh(comm=MPI.COMM_SELF, **loc))
        mid, own = m.node_mid, m.node_mid[:m.n_own_nodes]
        got = {"viscous": cellops.viscous(m, mu).apply(u[mid]),
               "gradient": cellops.gradient(m).apply(p[mid]),
               "pressure_rhs": cellops.pressure_rhs(m, tau_mid[m.cell_gid], 1.7).apply(u[mid], p[mid], pi[mid])}
        for name, ref in want.items():
            assert got[name].shape == ref[own].shape
            assert np.abs(got[name] - ref[own]).max() <= 1e-13 * np.abs(ref).max(), name
        y = PETSc.Vec().createSeq(m.n_own_nodes * d, comm=MPI.COMM_SELF)
        cellops.viscous(m, mu).mult(u[mid], into=y)          # into a Vec: interleaved dofs
        assert np.abs(y.getArray() - want["viscous"][own].ravel()).max() <= 1e-13 * np.abs(want["viscous"]).max()


def test_cell_operators_equal_the_matrices_2d():
    _check(square_mesh(10))


def test_cell_operators_equal_the_matrices_3d(tmp_path):
    _check(read_gmsh(_box_mesh(tmp_path / "b.msh", size=0.15)))


def test_gradient_by_hand():
    """One right triangle (0,0), (1,0), (0,1), area 1/2, p = x: G p = |K| / 3 (1, 0) at each vertex."""
    cells = np.array([[0, 1, 2]])
    bary = np.array([[[1.0, -1.0, -1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]])
    out = np.empty((3, 2))
    cellops.gradient_apply(cells, np.array([0.5]), bary, np.array([[0.0], [1.0], [0.0]]), out, (0, 0))
    assert np.allclose(out, [[1 / 6, 0.0]] * 3)
    # u = (x, y): div 2, -rho C u = -rho |K| / 3 * 2 = -1/3 at each vertex (rho = 1); with
    # p = x and pi = (1, 0) = grad p the stabilisation is 0
    rhs = np.empty((3, 1))
    cellops.pressure_rhs_apply(cells, np.array([0.5]), bary, np.array([0.8]), 1.0,
                               np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]),
                               np.array([[0.0], [1.0], [0.0]]), np.array([[1.0, 0.0]] * 3), rhs, (0, 0))
    assert np.allclose(rhs, -1 / 3)
    # pi = 0: + tau |K| grad N_q . (-grad p) = -0.8 * 0.5 * (dN_q/dx) = 0.4, -0.4, 0
    cellops.pressure_rhs_apply(cells, np.array([0.5]), bary, np.array([0.8]), 0.0,
                               np.zeros((3, 2)), np.array([[0.0], [1.0], [0.0]]), np.zeros((3, 2)), rhs, (0, 0))
    assert np.allclose(rhs[:, 0], [0.4, -0.4, 0.0])

