"""Particle -> node projection over the shadow regions: exactness and the empty-node value."""
import numpy as np
import pytest
from mpi4py import MPI

from pfem2mpi import particles as P
from pfem2mpi.parallel import ghost_vec
from pfem2mpi.projection import NMOM, project

from conftest import local_meshes


@pytest.fixture(scope="module")
def mesh(dfg_gm):
    return local_meshes(dfg_gm, 1)[0]


def run_projection(m, parts, values, fallback, linear=True):
    mom = ghost_vec(MPI.COMM_SELF, m.n_own_nodes, m.n_nodes, m.ghost_nodes.astype(np.int32), NMOM)
    return project(m, parts.x, values, parts.cell, mom, fallback, linear=linear)


def test_linear_field_is_projected_exactly(mesh):
    m = mesh
    parts = P.initial_particles(m, 3, np.zeros((len(m.points), 2)))
    f = lambda x: np.stack([1.0 + 2.0 * x[:, 0] - 3.0 * x[:, 1], -0.5 + x[:, 0] + 4 * x[:, 1]], 1)  # noqa
    out, empty = run_projection(m, parts, f(parts.x), np.full((len(m.points), 2), np.nan))
    assert len(empty) == 0
    err = np.abs(out - f(m.points)).max()
    assert err < 1e-10


def test_linear_projection_with_random_particles(mesh):
    """One to three particles at random places in each sub-element: still exact for linear data
    wherever the fit is well posed, and never worse than the shadow-region mean elsewhere."""
    m = mesh
    rng = np.random.default_rng(0)
    parts = P.initial_particles(m, 3, np.zeros((len(m.points), 2)))
    lam = rng.dirichlet([1, 1, 1], size=len(parts))
    parts.x = np.einsum("pk,pkd->pd", lam, m.points[m.cells[parts.cell]])
    parts.keep(rng.random(len(parts)) < 0.6)
    f = lambda x: np.stack([x[:, 0] + x[:, 1], 2 * x[:, 0]], 1)  # noqa
    out, empty = run_projection(m, parts, f(parts.x), np.zeros((len(m.points), 2)))
    mean, _ = run_projection(m, parts, f(parts.x), np.zeros((len(m.points), 2)), linear=False)
    assert len(empty) < 0.05 * m.n_own_nodes          # a few nodes lose all their particles
    assert np.isfinite(out).all()
    exact = np.abs(out - f(m.points)).max(axis=1) < 1e-9
    assert exact.mean() > 0.95
    assert np.abs(out - f(m.points)).max() <= np.abs(mean - f(m.points)).max() + 1e-12


def test_constant_field_mean_projection(mesh):
    m = mesh
    parts = P.initial_particles(m, 1, np.zeros((len(m.points), 2)))
    out, empty = run_projection(m, parts, np.tile([2.0, -1.0], (len(parts), 1)),
                                np.zeros((len(m.points), 2)), linear=False)
    assert np.abs(out - [2.0, -1.0]).max() < 1e-14


def test_node_without_particles_takes_the_fallback(mesh):
    m = mesh
    parts = P.initial_particles(m, 2, np.zeros((len(m.points), 2)))
    # remove every particle from the shadow region of node 0
    sub = P.subelement(parts.x, parts.cell, m.bary)
    node = m.cells[parts.cell, sub]
    parts.keep(node != 0)
    fallback = np.tile([7.0, 8.0], (len(m.points), 1))
    out, empty = run_projection(m, parts, np.ones((len(parts), 2)), fallback)
    assert list(empty) == [0]
    assert np.array_equal(out[0], [7.0, 8.0])
    assert np.allclose(out[1:], 1.0)


def test_backtracked_value_of_an_empty_node(mesh):
    """The solver's value for a node no particle reached: the increment a particle arriving there
    along the streamline would bring.  Uniform V and constant a: exactly dt * a."""
    from pfem2mpi.mesh import OPEN
    m = mesh
    V = np.tile([1.0, 0.2], (len(m.points), 1))
    A = np.tile([0.5, -1.0], (len(m.points), 1))
    node_cell = np.zeros(len(m.points), dtype=np.int64)
    node_cell[m.cells.ravel()] = np.repeat(np.arange(len(m.cells)), 3)
    node_h = np.full(len(m.points), np.inf)
    np.minimum.at(node_h, m.cells.ravel(), np.repeat(m.h, 3))
    interior = np.flatnonzero((m.points[:, 0] > 0.5) & (m.points[:, 0] < 2.0) &
                              (np.abs(m.points[:, 1] - 0.2) < 0.15) &
                              (np.linalg.norm(m.points - [0.2, 0.2], axis=1) > 0.3))
    out = np.full((len(m.points), 2), np.nan)
    kind = np.where(m.edge_bnd >= 0, OPEN, -1)
    failed = P.backtrack(interior, node_cell, V, A, 0.1, 0.25, 50, m.points, m.cells, m.bary,
                         m.nbr, kind, node_h, out)
    assert failed == 0
    assert np.allclose(out[interior], [0.05, -0.1], atol=1e-13)
    # a linear field u = (y, 0) transported by itself: V(x_d) - V(x_i) = -dt * v * 1 = 0 for v = 0
    V2 = np.stack([m.points[:, 1], np.zeros(len(m.points))], 1)
    out2 = np.full((len(m.points), 2), np.nan)
    P.backtrack(interior, node_cell, V2, 0 * A, 0.1, 0.25, 50, m.points, m.cells, m.bary,
                m.nbr, kind, node_h, out2)
    assert np.abs(out2[interior]).max() < 1e-12
