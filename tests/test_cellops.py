"""The cell-by-cell operator products (cellops) against the assembled element matrices of fem.py,
on the owned rows of each part of a partitioned mesh (so the ghost cells complete them), in 2D
and 3D; and one product by hand."""
import numpy as np
import pytest

from pfem2mpi import cellops, fem
from pfem2mpi.mesh import read_gmsh

from conftest import local_meshes
from test_tet import _box_mesh


@pytest.fixture(scope="module")
def box(tmp_path_factory):
    return read_gmsh(_box_mesh(tmp_path_factory.mktemp("box") / "box.msh", size=0.25))


def _check(m, rng):
    d, n, no = m.dim, m.dim + 1, m.n_own_nodes
    nl = len(m.points)
    c = (m.cells, m.area, m.grad)
    tau = rng.uniform(0.5, 2.0, len(m.cells))
    p, V, Pi = rng.normal(size=nl), rng.normal(size=(nl, d)), rng.normal(size=(nl, d))

    def mat(element, rbs, cbs):
        return fem.assemble(m, element, rbs, cbs).csr

    def close(a, b):
        assert np.abs(a - b).max() <= 1e-12 * max(1.0, np.abs(b).max())

    G = mat(lambda sl: fem.element_gradient(m.area[sl], m.grad[sl]), d, 1)
    close(cellops.gradient(*c, p, np.empty((nl, d)))[:no].ravel(), G @ p)
    C = mat(lambda sl: fem.element_divergence(m.area[sl], m.grad[sl]), 1, d)
    close(cellops.divergence(*c, V, np.empty(nl))[:no], C @ V.ravel())
    L = mat(lambda sl: tau[sl, None, None] * fem.element_laplace(m.area[sl], m.grad[sl]), 1, 1)
    close(cellops.laplace(*c, tau, p, np.empty(nl))[:no], L @ p)
    S_Pi = mat(lambda sl: fem.element_stab_projection(m.area[sl], m.grad[sl], tau[sl]), 1, d)
    close(cellops.stab(*c, tau, p, Pi, np.empty(nl))[:no], L @ p - S_Pi @ Pi.ravel())
    K = mat(lambda sl: fem.element_viscous(m.area[sl], m.grad[sl], 0.7), d, d)
    M = mat(lambda sl: fem.element_vector_mass(m.area[sl], n, d), d, d)
    close(cellops.viscous_mass(*c, 0.7, 1.3, V, np.empty((nl, d)))[:no].ravel(),
          K @ V.ravel() + 1.3 * (M @ V.ravel()))


@pytest.mark.parametrize("nparts", [1, 3])
def test_cell_products_equal_the_assembled_matrices_2d(dfg_gm, nparts):
    rng = np.random.default_rng(1)
    for m in local_meshes(dfg_gm, nparts):
        _check(m, rng)


@pytest.mark.parametrize("nparts", [1, 2])
def test_cell_products_equal_the_assembled_matrices_3d(box, nparts):
    rng = np.random.default_rng(2)
    for m in local_meshes(box, nparts):
        assert m.dim == 3
        _check(m, rng)


def test_gradient_and_viscous_by_hand_on_one_triangle():
    """Triangle (0,0), (1,0), (0,1): area 1/2, grad N = (-1,-1), (1,0), (0,1).  p = x: G p =
    area/3 (1, 0) at each vertex.  V = (y, 0) (simple shear, du/dy = 1): the stress
    mu (grad u + grad u^T) = mu [[0, 1], [1, 0]] tested with grad N_i: K V at vertex i =
    mu area (dN_i/dy, dN_i/dx)."""
    cells = np.array([[0, 1, 2]])
    vol, grad = np.array([0.5]), np.array([[[-1.0, -1.0], [1.0, 0.0], [0.0, 1.0]]])
    out = cellops.gradient(cells, vol, grad, np.array([0.0, 1.0, 0.0]), np.empty((3, 2)))
    assert np.allclose(out, [[1 / 6, 0.0]] * 3)
    V = np.array([[0.0, 0], [0, 0], [1, 0]])
    out = cellops.viscous_mass(cells, vol, grad, 2.0, 0.0, V, np.empty((3, 2)))
    assert np.allclose(out, [[-1.0, -1.0], [0.0, 1.0], [1.0, 0.0]])
    # the mass: V = 1 everywhere gives the lumped mass area/3 per vertex
    out = cellops.viscous_mass(cells, vol, grad, 0.0, 1.0, np.ones((3, 2)), np.empty((3, 2)))
    assert np.allclose(out, 1 / 6)
