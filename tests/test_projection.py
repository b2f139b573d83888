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
                         m.h, m.nbr, kind, node_h, out)
    assert failed == 0
    assert np.allclose(out[interior], [0.05, -0.1], atol=1e-13)
    # a linear field u = (y, 0) transported by itself: V(x_d) - V(x_i) = -dt * v * 1 = 0 for v = 0
    V2 = np.stack([m.points[:, 1], np.zeros(len(m.points))], 1)
    out2 = np.full((len(m.points), 2), np.nan)
    P.backtrack(interior, node_cell, V2, 0 * A, 0.1, 0.25, 50, m.points, m.cells, m.bary,
                m.h, m.nbr, kind, node_h, out2)
    assert np.abs(out2[interior]).max() < 1e-12


# ------------------------------------------------------------------------- tetrahedra (d = 3)
from pfem2mpi.projection import NMOM as NMOM2, nmom  # noqa: E402

from test_particles import cube_mesh  # noqa: E402

B3 = np.array([[1.0, 2.0, -1.0], [0.5, -3.0, 2.0], [4.0, 0.0, 1.5]])
C3 = np.array([0.25, -1.0, 2.0])


def linear3(x):
    return C3 + x @ B3.T


@pytest.fixture(scope="module")
def cube():
    return cube_mesh(3)


def run3(m, x, values, cell, fallback, linear=True, min_det=None):
    mom = ghost_vec(MPI.COMM_SELF, m.n_own_nodes, m.n_nodes, np.empty(0, dtype=np.int32), nmom(3))
    return project(m, x, values, cell, mom, fallback, linear=linear, min_det=min_det)


def test_moment_counts():
    # S0 1, S1 d, S2 d (d + 1) / 2, F0 d, F1 d^2
    assert nmom(2) == NMOM2 == NMOM == 12
    assert nmom(3) == 1 + 3 + 6 + 3 + 9 == 22


def test_linear_field_is_projected_exactly_3d(cube):
    """Four particles per sub-element: exact at the interior nodes and on the faces of the cube.
    On its edges and corners the shadow region is a wedge / an octant and the centred second
    moments are flat: with the 2D threshold (det C > 1e-3 r2^3; det C / r2^3 about 6e-4 there)
    the fit falls back to the weighted mean sum w f / sum w, w = lambda_node(x_p); with the 3D
    default (projection.MIN_DET[3] = 1.5e-4) they are fitted exactly too."""
    m = cube
    parts = P.initial_particles(m, 4, np.zeros((len(m.points), 3)))
    f = linear3(parts.x)
    out, empty = run3(m, parts.x, f, parts.cell, np.full((len(m.points), 3), np.nan), min_det=1e-3)
    assert len(empty) == 0 and out.shape == (64, 3)
    on = ((m.points == 0) | (m.points == 1)).sum(axis=1)       # boundary planes through a node
    full = on <= 1
    assert full.sum() == 8 + 24
    assert np.abs(out[full] - linear3(m.points[full])).max() < 1e-10
    sub = P.subelement(parts.x, parts.cell, m.bary)
    node = m.cells[parts.cell, sub]
    w = m.bary[parts.cell, sub, 0] + np.einsum("pa,pa->p", m.bary[parts.cell, sub, 1:], parts.x)
    mean = np.stack([np.bincount(node, w * f[:, a], minlength=64) for a in range(3)], 1) / \
        np.bincount(node, w, minlength=64)[:, None]
    assert np.abs(out[~full] - mean[~full]).max() < 1e-12
    # with the 3D default the edges are fitted exactly too; the 8 corners (an octant's shadow
    # region, det C / r2^3 below 1.5e-4) keep the weighted mean
    out, _ = run3(m, parts.x, f, parts.cell, np.zeros((64, 3)))
    exact = np.abs(out - linear3(m.points)).max(axis=1) < 1e-10
    assert exact[on <= 2].all() and (on == 3).sum() == 8 and exact[on == 3].sum() == 0
    assert np.abs(out[~exact] - mean[~exact]).max() < 1e-12
    # and with min_det 1e-5 every node
    out, _ = run3(m, parts.x, f, parts.cell, np.zeros((64, 3)), min_det=1e-5)
    assert np.abs(out - linear3(m.points)).max() < 1e-10


def test_corner_takes_the_weighted_mean_3d(cube):
    """One particle per sub-element (the pattern point on the median, lambda_s = 0.55): an
    interior node has 24 (its 24 tets) around it and the fit is exact; the corner (1, 0, 0) lies
    in only 2 tets, its 2 particles span a line, and it gets their weighted mean."""
    m = cube
    parts = P.initial_particles(m, 1, np.zeros((len(m.points), 3)))
    f = linear3(parts.x)
    out, empty = run3(m, parts.x, f, parts.cell, np.full((len(m.points), 3), np.nan))
    assert len(empty) == 0
    interior = np.flatnonzero((np.abs(m.points - 0.5) < 0.4).all(axis=1))
    assert np.abs(out[interior] - linear3(m.points[interior])).max() < 1e-10
    corner = int(np.flatnonzero((m.points == [1, 0, 0]).all(axis=1))[0])
    sub = P.subelement(parts.x, parts.cell, m.bary)
    mine = np.flatnonzero(m.cells[parts.cell, sub] == corner)
    assert len(mine) == 2
    lam = m.bary[parts.cell[mine], sub[mine], 0] + np.einsum("pa,pa->p", m.bary[parts.cell[mine], sub[mine], 1:],
                                                             parts.x[mine])
    assert np.allclose(lam, 0.55)
    assert np.allclose(out[corner], f[mine].mean(axis=0), rtol=0, atol=1e-13)
    assert np.abs(out[corner] - linear3(m.points[corner])).max() > 0.05    # not the linear fit
    # the mean projection everywhere: a constant field exactly
    out, _ = run3(m, parts.x, np.tile([2.0, -1.0, 0.5], (len(parts), 1)), parts.cell,
                  np.zeros((len(m.points), 3)), linear=False)
    assert np.abs(out - [2.0, -1.0, 0.5]).max() < 1e-14


def test_node_without_particles_takes_the_fallback_3d(cube):
    m = cube
    parts = P.initial_particles(m, 2, np.zeros((len(m.points), 3)))
    sub = P.subelement(parts.x, parts.cell, m.bary)
    parts.keep(m.cells[parts.cell, sub] != 21)            # node 21 = (1/3, 1/3, 1/3)
    fallback = np.tile([7.0, 8.0, 9.0], (len(m.points), 1))
    out, empty = run3(m, parts.x, np.ones((len(parts), 3)), parts.cell, fallback)
    assert list(empty) == [21]
    assert np.array_equal(out[21], [7.0, 8.0, 9.0])
    assert np.allclose(np.delete(out, 21, axis=0), 1.0)


def test_fit_by_hand_3d():
    """Four particles at node 0 (the origin) of a one-node moment array: x_p = e_a / 10 and the
    origin, unit weights, values f = 1 + x + 2y + 3z: the fit returns f(0) = 1; three of them
    (coplanar with the node offsets) fall back to the mean."""
    from pfem2mpi.projection import fit
    xs = np.array([[0.0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]])
    f = 1 + xs @ [1.0, 2.0, 3.0]
    mom = np.zeros((2, nmom(3)))
    for q, n in ((0, 4), (1, 3)):
        m = mom[q]
        x, v = xs[:n] if q == 0 else xs[1:], f[:n] if q == 0 else f[1:]
        m[0] = len(x)
        m[1:4] = x.sum(axis=0)
        m[4:10] = [(x[:, a] * x[:, b]).sum() for a in range(3) for b in range(a, 3)]
        m[10] = v.sum()            # one component: the others zero
        m[13:16] = (v[:, None] * x).sum(axis=0)
    out = np.empty((2, 3))
    fit(mom, np.zeros((2, 3)), out, 1e-3)
    assert out[0, 0] == pytest.approx(1.0, abs=1e-12) and np.allclose(out[0, 1:], 0.0)
    # three points x = e_a / 10: centred moments are rank 2 -> mean of 1.1, 1.2, 1.3
    assert out[1, 0] == pytest.approx(1.2, abs=1e-12)


def test_projection_of_increments_minus_a_nodal_field(mesh):
    """project(values, minus=F) projects values_p - F(x_p) without the caller's copy: the same
    bits as projecting the difference formed first; a linear field minus a linear field is exact."""
    m = mesh
    parts = P.initial_particles(m, 2, np.zeros((len(m.points), 2)))
    rng = np.random.default_rng(3)
    v = rng.normal(size=parts.x.shape)
    F = rng.normal(size=(len(m.points), 2))
    Fp = np.empty_like(v)
    P.interpolate(F, parts.x, parts.cell, m.cells, m.bary, Fp)
    fb = np.zeros((len(m.points), 2))
    a, _ = run_projection(m, parts, v - Fp, fb)
    mom = ghost_vec(MPI.COMM_SELF, m.n_own_nodes, m.n_nodes, m.ghost_nodes.astype(np.int32), NMOM)
    b, _ = project(m, parts.x, v, parts.cell, mom, fb, minus=F)
    assert np.array_equal(a, b)
    # v_p = 3 + 2 x - y, F = 1 + x (first component): the increment 2 + x - y projects exactly
    lin = lambda x: np.stack([3.0 + 2 * x[:, 0] - x[:, 1], 0 * x[:, 0]], 1)   # noqa
    F = np.stack([1.0 + m.points[:, 0], 0 * m.points[:, 0]], 1)
    c, _ = project(m, parts.x, lin(parts.x), parts.cell, mom, fb, minus=F)
    assert np.abs(c[:, 0] - (2.0 + m.points[:, 0] - m.points[:, 1])).max() < 1e-10
