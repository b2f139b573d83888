"""Location, X-IVAS transport, seeding and reseeding of particles (serial kernels)."""
import numpy as np
import pytest

from pfem2mpi import particles as P
from pfem2mpi.mesh import OPEN, WALL

from conftest import local_meshes


@pytest.fixture(scope="module")
def cavity(cavity_gm):
    return local_meshes(cavity_gm, 1)[0]


def brute_force_cell(m, x):
    lam = m.bary[:, :, 0] + m.bary[:, :, 1] * x[0] + m.bary[:, :, 2] * x[1]
    return np.flatnonzero(lam.min(axis=1) >= -1e-12)


def test_walk_finds_the_containing_cell(cavity):
    m = cavity
    rng = np.random.default_rng(1)
    kind = np.where(m.edge_bnd >= 0, WALL, -1)
    for x in rng.uniform(0.001, 0.999, size=(300, 2)):
        start = int(rng.integers(m.n_own_cells))
        r, c, l0, l1, l2 = P.walk(start, x[0], x[1], m.bary, m.nbr, kind)
        assert r == P.FOUND
        assert c in brute_force_cell(m, x)
        assert l0 + l1 + l2 == pytest.approx(1.0)
        assert np.allclose(np.array([l0, l1, l2]) @ m.points[m.cells[c]], x)


def test_walk_reports_walls_and_open_boundaries(cavity):
    m = cavity
    wall = np.where(m.edge_bnd >= 0, WALL, -1)
    opn = np.where(m.edge_bnd >= 0, OPEN, -1)
    assert P.walk(0, 1.5, 0.5, m.bary, m.nbr, wall)[0] == P.HIT_WALL
    assert P.walk(0, 1.5, 0.5, m.bary, m.nbr, opn)[0] == P.HIT_OPEN


def test_subelement_is_the_vertex_region(cavity):
    m = cavity
    parts = P.initial_particles(m, 3, np.zeros((len(m.points), 2)))
    sub = P.subelement(parts.x, parts.cell, m.bary)
    # seeding pattern j of sub-element s lies in sub-element s
    s_expected = (parts.pid // 3) % 3
    assert np.array_equal(sub, s_expected)
    assert len(parts) == 9 * m.n_own_cells
    assert len(np.unique(parts.pid)) == len(parts)


def transport(m, V, A, dt, steps, courant=0.25):
    parts = P.initial_particles(m, 2, V)
    x0 = parts.x.copy()
    kind = np.where(m.edge_bnd >= 0, OPEN, -1)
    for _ in range(steps):
        P.substeps(parts.x, parts.cell, V, dt, courant, 50, m.points, m.cells, m.bary, m.h,
                   parts.nsub, parts.dts)
        parts.status[:] = P.ACTIVE
        P.advect(parts.x, parts.v, parts.cell, parts.nsub, parts.dts, parts.status, V, A,
                 m.points, m.cells, m.bary, m.nbr, kind, m.n_own_cells)
    return parts, x0


def test_constant_field_is_transported_exactly(cavity):
    m = cavity
    V = np.tile([0.3, -0.2], (len(m.points), 1))
    parts, x0 = transport(m, V, np.zeros_like(V), 0.1, 3)
    inside = parts.status == P.DONE
    assert inside.sum() > 0.5 * len(parts)
    assert np.abs(parts.x[inside] - (x0[inside] + 0.3 * np.array([0.3, -0.2]))).max() < 1e-13
    assert np.abs(parts.v[inside] - [0.3, -0.2]).max() < 1e-13
    assert (parts.status[~inside] == P.OUTFLOW).all()
    # every DONE particle is located in its cell
    lam = np.einsum("pkd,pd->pk", m.bary[parts.cell[inside], :, 1:], parts.x[inside]) + \
        m.bary[parts.cell[inside], :, 0]
    assert lam.min() >= -1e-12


def test_constant_acceleration_integrates_velocity(cavity):
    m = cavity
    V = np.zeros((len(m.points), 2))
    A = np.tile([1.0, 2.0], (len(m.points), 1))
    parts, x0 = transport(m, V, A, 0.05, 4)
    assert np.allclose(parts.v, [0.2, 0.4], atol=1e-13)
    assert np.array_equal(parts.x, x0)


def test_rotation_streamline_stays_on_circle(cavity):
    """Solid-body rotation about (0.5, 0.5): midpoint sub-steps keep the radius to O(dt^2)."""
    m = cavity
    xc = m.points - 0.5
    V = np.stack([-xc[:, 1], xc[:, 0]], 1)
    parts, x0 = transport(m, V, np.zeros_like(V), 0.5, 4, courant=0.05)
    r0 = np.linalg.norm(x0 - 0.5, axis=1)
    r1 = np.linalg.norm(parts.x - 0.5, axis=1)
    sel = r0 < 0.4
    assert np.abs(r1[sel] - r0[sel]).max() < 2e-3


def test_reseed_bounds_counts_and_keeps_ids_unique(cavity):
    m = cavity
    V = np.zeros((len(m.points), 2))
    parts = P.initial_particles(m, 3, V)
    # empty one sub-element and overfill another by moving particles
    sub = P.subelement(parts.x, parts.cell, m.bary)
    parts.keep(~((parts.cell == 0) & (sub == 0)))
    added, deleted = P.reseed(m, parts, 1, 2, step=5, V=V)
    sub = P.subelement(parts.x, parts.cell, m.bary)
    count = np.bincount(parts.cell * 3 + sub, minlength=3 * m.n_own_cells)
    assert count.min() >= 1 and count.max() <= 2
    assert added == 1
    assert deleted == m.n_own_cells * 3 - 1    # every other sub-element had 3 > 2
    assert len(np.unique(parts.pid)) == len(parts)
    # the survivors are the smallest ids of each sub-element
    assert np.all(parts.pid % 3 <= 1)


def test_walk_around_a_reentrant_corner():
    """A point beyond a wall edge *and* beyond an interior edge is found across the interior one."""
    from mpi4py import MPI
    from pfem2mpi.mesh import GlobalMesh, Mesh, geometry, split
    pts = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [2.0, -0.8]])
    cells = np.array([[0, 1, 2], [1, 3, 2]])
    bedges = np.array([[0, 1], [1, 3], [3, 2], [2, 0]])
    gm = GlobalMesh(pts, cells, bedges, np.zeros(4, dtype=np.int64), ["wall"])
    m = geometry(Mesh(comm=MPI.COMM_SELF, **split(gm, 1)[0]))
    kind = np.where(m.edge_bnd >= 0, WALL, -1)
    a = int(np.flatnonzero(m.cell_gid == 0)[0])
    r, c, l0, l1, l2 = P.walk(a, 1.1, -0.06, m.bary, m.nbr, kind)
    assert r == P.FOUND
    assert m.cell_gid[c] == 1
    assert min(l0, l1, l2) >= 0
