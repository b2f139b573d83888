"""Location, X-IVAS transport, seeding and reseeding of particles (serial kernels)."""
import numpy as np
import pytest

from pfem2mpi import particles as P
from pfem2mpi.mesh import EDGE_KIND, OPEN, WALL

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
    kind = np.where(m.edge_bnd >= 0, WALL, -1).astype(EDGE_KIND)
    for x in rng.uniform(0.001, 0.999, size=(300, 2)):
        start = int(rng.integers(m.n_own_cells))
        r, c, l0, l1, l2 = P.walk(start, x[0], x[1], m.bary, m.nbr, kind)
        assert r == P.FOUND
        assert c in brute_force_cell(m, x)
        assert l0 + l1 + l2 == pytest.approx(1.0)
        assert np.allclose(np.array([l0, l1, l2]) @ m.points[m.cells[c]], x)


def test_walk_reports_walls_and_open_boundaries(cavity):
    m = cavity
    wall = np.where(m.edge_bnd >= 0, WALL, -1).astype(EDGE_KIND)
    opn = np.where(m.edge_bnd >= 0, OPEN, -1).astype(EDGE_KIND)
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
    # (the facet kinds in the production dtype: another would compile the kernels anew, 2 min)
    parts = P.initial_particles(m, 2, V)
    x0 = parts.x.copy()
    kind = np.where(m.edge_bnd >= 0, OPEN, -1).astype(EDGE_KIND)
    for _ in range(steps):
        P.substeps(parts.x, parts.cell, V, dt, courant, 50, m.points, m.cells, m.bary, m.h,
                   parts.nsub, parts.ntot)
        parts.status[:] = P.ACTIVE
        P.advect(parts.x, parts.v, parts.cell, parts.nsub, parts.ntot, dt, parts.status, V, A,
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
    added, deleted, stray, counts = P.reseed(m, parts, 1, 2, step=5, V=V)
    sub = P.subelement(parts.x, parts.cell, m.bary)
    count = np.bincount(parts.cell * 3 + sub, minlength=3 * m.n_own_cells)
    assert count.min() >= 1 and count.max() <= 2
    assert stray is None and np.array_equal(counts.ravel(), count)   # the audit of the new set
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
    kind = np.where(m.edge_bnd >= 0, WALL, -1).astype(EDGE_KIND)
    a = int(np.flatnonzero(m.cell_gid == 0)[0])
    r, c, l0, l1, l2 = P.walk(a, 1.1, -0.06, m.bary, m.nbr, kind)
    assert r == P.FOUND
    assert m.cell_gid[c] == 1
    assert min(l0, l1, l2) >= 0


# ------------------------------------------------------------------------- tetrahedra (d = 3)
from types import SimpleNamespace  # noqa: E402

from pfem2mpi import simplex  # noqa: E402


def cube_mesh(n, open_x1=False):
    """The unit cube on an n^3 grid, each sub-cube split into the 6 Kuhn tetrahedra (one per
    order in which the path from its corner 000 to 111 adds the unit steps: conforming), with
    geometry, neighbours across faces and boundary face kinds (WALL, or OPEN on x = 1)."""
    g = np.arange(n + 1)
    I, J, K = np.meshgrid(g, g, g, indexing="ij")
    points = np.stack([I.ravel(), J.ravel(), K.ravel()], 1) / n
    node = lambda i, j, k: (i * (n + 1) + j) * (n + 1) + k  # noqa: E731
    cells = []
    for i, j, k in np.ndindex(n, n, n):
        for perm in ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)):
            v = np.array([i, j, k])
            tet = [node(*v)]
            for a in perm:
                v = v.copy()
                v[a] += 1
                tet.append(node(*v))
            cells.append(tet)
    cells = np.array(cells, dtype=np.int64)
    vol = simplex.signed_measure(points[cells])
    cells[vol < 0] = cells[vol < 0][:, [0, 2, 1, 3]]           # positively oriented
    vol, bary, grad, h = simplex.cell_geometry(points, cells)
    # neighbours: the two (cell, face) with the same sorted vertex tuple
    faces = np.sort(cells[:, simplex.FACES[3]], axis=2).reshape(-1, 3)
    _, inv, cnt = np.unique(faces, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    order = np.argsort(inv, kind="stable")
    nbr = np.full(4 * len(cells), -1, dtype=np.int64)
    shared = cnt[inv[order]] == 2
    a, b = order[shared][0::2], order[shared][1::2]
    assert np.array_equal(inv[a], inv[b])
    nbr[a], nbr[b] = b // 4, a // 4
    nbr = nbr.reshape(-1, 4)
    kind = np.where(nbr == -1, WALL, -1).astype(EDGE_KIND)
    if open_x1:
        centre = points[cells[:, simplex.FACES[3]]].mean(axis=2)   # (nc, 4, 3) face centroids
        kind[(nbr == -1) & (centre[..., 0] > 1 - 1e-12)] = OPEN
    return SimpleNamespace(points=points, cells=cells, bary=bary, grad=grad, h=h, vol=vol, nbr=nbr,
                           edge_kind=kind, n_own_cells=len(cells), n_cells=len(cells),
                           cell_gid=np.arange(len(cells)), n_own_nodes=len(points),
                           n_nodes=len(points))


@pytest.fixture(scope="module")
def cube():
    return cube_mesh(3, open_x1=True)


def lam3(m, cell, x):
    return m.bary[cell, :, 0] + np.einsum("pka,pa->pk", m.bary[cell, :, 1:], x)


def test_cube_mesh_is_a_conforming_tet_mesh(cube):
    m = cube
    assert m.cells.shape == (6 * 27, 4)
    assert m.vol.min() > 0 and np.isclose(m.vol.sum(), 1.0)
    assert np.allclose(m.vol, 1 / 162)
    assert (m.nbr == -1).sum() == 6 * 2 * 9          # 2 boundary triangles per boundary square
    assert (m.edge_kind == OPEN).sum() == 2 * 9
    # neighbours are symmetric
    c, k = np.nonzero(m.nbr >= 0)
    assert all(c[i] in m.nbr[m.nbr[c[i], k[i]]] for i in range(len(c)))


def test_walk_finds_the_containing_tet(cube):
    m = cube
    rng = np.random.default_rng(3)
    for x in rng.uniform(0.001, 0.999, size=(200, 3)):
        start = int(rng.integers(len(m.cells)))
        r, c, *lam = P.walk(start, x[0], x[1], x[2], m.bary, m.nbr, m.edge_kind)
        assert r == P.FOUND
        brute = np.flatnonzero(lam3(m, np.arange(len(m.cells)), np.tile(x, (len(m.cells), 1))).min(axis=1)
                               >= -1e-12)
        assert c in brute
        assert len(lam) == 4 and sum(lam) == pytest.approx(1.0)
        assert np.allclose(np.array(lam) @ m.points[m.cells[c]], x, atol=1e-14)
    # beyond the wall x = 0, beyond the open face x = 1
    assert P.walk(0, -0.5, 0.5, 0.5, m.bary, m.nbr, m.edge_kind)[0] == P.HIT_WALL
    assert P.walk(0, 1.5, 0.5, 0.5, m.bary, m.nbr, m.edge_kind)[0] == P.HIT_OPEN
    halo = m.nbr.copy()
    halo[halo == -1] = -2
    assert P.walk(0, 1.5, 0.5, 0.5, m.bary, halo, m.edge_kind)[0] == P.HIT_HALO


def test_subelement_is_the_largest_coordinate_3d(cube):
    m = cube
    rng = np.random.default_rng(4)
    cell = rng.integers(len(m.cells), size=500)
    lam = rng.dirichlet([1, 1, 1, 1], size=500)
    x = np.einsum("pk,pkd->pd", lam, m.points[m.cells[cell]])
    sub = P.subelement(x, cell, m.bary)
    assert np.array_equal(sub, lam.argmax(axis=1))
    # a hand-made point: lambda = (0.1, 0.2, 0.6, 0.1) in cell 5 is in the sub-element of vertex 2
    x = np.array([[0.1, 0.2, 0.6, 0.1]]) @ m.points[m.cells[5]]
    assert P.subelement(x, np.array([5]), m.bary)[0] == 2


def test_seeding_3d_counts_positions_and_ids(cube):
    m = cube
    nc = len(m.cells)
    assert P.n_pattern(3) == 4 and P.n_pattern(2) == 3
    V = np.tile([0.1, 0.2, 0.3], (len(m.points), 1))
    parts = P.initial_particles(m, 4, V)
    assert parts.dim == 3 and parts.x.shape == (16 * nc, 3) and parts.v.shape == (16 * nc, 3)
    assert np.allclose(parts.v, [0.1, 0.2, 0.3])
    bad, counts = P.audit(parts.x, parts.cell, m.bary, nc, 1e-12)
    assert bad == -1 and counts.shape == (nc, 4) and (counts == 4).all()
    # ids: ((step 4 Nc + 4 c + s) 4 + j), unique; the particle lies in sub-element s, at PATTERN[j]
    assert len(np.unique(parts.pid)) == len(parts)
    j, s, c = parts.pid % 4, (parts.pid // 4) % 4, parts.pid // 16
    assert np.array_equal(c, parts.cell)
    assert np.array_equal(P.subelement(parts.x, parts.cell, m.bary), s)
    lam = lam3(m, parts.cell, parts.x)
    rows = np.arange(len(parts))
    assert np.allclose(lam[rows, s], P.PATTERNS[3][j, 0], atol=1e-13)
    others = lam.copy()
    others[rows, s] = -1
    assert (lam[rows, s] - others.max(axis=1)).min() > 0.09       # well inside the sub-element
    assert np.allclose(lam.sum(axis=1), 1.0)
    # the same cells seeded on a "rank" holding only some of them, in another order: same ids
    # and positions
    sel = np.arange(nc)[::-3][:20]
    sub = SimpleNamespace(points=m.points, cells=m.cells[sel], bary=m.bary[sel], n_own_cells=len(sel),
                          n_cells=nc, cell_gid=sel)
    p2 = P.seed(sub, np.full((len(sel), 4), 2), 7, np.ones((len(sel), 4), dtype=np.int64), V)
    p1 = P.seed(m, np.full((nc, 4), 2), 7, np.ones((nc, 4), dtype=np.int64), V)
    o1, o2 = np.argsort(p1.pid), np.argsort(p2.pid)
    common = np.isin(p1.pid[o1], p2.pid)
    assert common.sum() == len(p2) == 8 * len(sel)
    assert np.array_equal(p1.x[o1][common], p2.x[o2])
    assert p2.pid.min() >= 7 * 4 * nc * 4 and set(p2.pid % 4) == {1, 2}


def test_reseed_3d(cube):
    m = cube
    nc = len(m.cells)
    V = np.zeros((len(m.points), 3))
    parts = P.initial_particles(m, 3, V)
    sub = P.subelement(parts.x, parts.cell, m.bary)
    parts.keep(~((parts.cell == 4) & (sub == 3)))      # empty one sub-element
    r = P.reseed(m, parts, 1, 2, step=2, V=V)
    assert r.added == 1 and r.deleted == 4 * nc - 1
    _, counts = P.audit(parts.x, parts.cell, m.bary, nc, 1e-12)
    assert counts.min() == 1 and counts.max() == 2 and counts[4, 3] == 1
    assert r.stray is None and np.array_equal(r.counts, counts)
    assert len(np.unique(parts.pid)) == len(parts)
    assert parts.pid.max() == ((2 * 4 * nc + 4 * 4 + 3) * 4 + 0)        # the new particle, j = 0


def transport3(m, V, A, dt, steps, courant=0.25, per_sub=2):
    parts = P.initial_particles(m, per_sub, V)
    x0, v0 = parts.x.copy(), parts.v.copy()
    for _ in range(steps):
        P.substeps(parts.x, parts.cell, V, dt, courant, 50, m.points, m.cells, m.bary, m.h,
                   parts.nsub, parts.ntot)
        parts.status[:] = P.ACTIVE
        P.advect(parts.x, parts.v, parts.cell, parts.nsub, parts.ntot, dt, parts.status, V, A,
                 m.points, m.cells, m.bary, m.nbr, m.edge_kind, m.n_own_cells)
    return parts, x0, v0


def test_uniform_field_moves_tets_particles_by_V_dt(cube):
    m = cube
    U = np.array([0.3, -0.2, 0.1])
    V = np.tile(U, (len(m.points), 1))
    a = np.array([1.0, -2.0, 0.5])
    A = np.tile(a, (len(m.points), 1))
    dt, steps = 0.1, 2
    parts, x0, v0 = transport3(m, V, A, dt, steps)
    end = x0 + steps * dt * U
    inside = (end > 1e-3).all(axis=1) & (end < 1 - 1e-3).all(axis=1)
    # the path of a particle that ends inside stays inside (a convex domain)
    done = parts.status == P.DONE
    assert inside.sum() > 0.5 * len(parts) and done[inside].all()
    assert np.abs(parts.x[inside] - end[inside]).max() < 1e-14
    assert np.abs(parts.v[inside] - (U + steps * dt * a)).max() < 1e-14
    assert P.audit(parts.x[done], parts.cell[done], m.bary, m.n_own_cells, 1e-12)[0] == -1
    assert (parts.nsub[done] == 0).all() and (parts.status[~done] == P.OUTFLOW).all()
    # the sub-steps follow |V| dt / (h courant), h = 1/3: ceil(0.374 * 3 / 0.25) = 5
    fresh = P.initial_particles(m, 1, V)
    P.substeps(fresh.x, fresh.cell, V, 1.0, 0.25, 50, m.points, m.cells, m.bary, m.h, fresh.nsub,
               fresh.ntot)
    assert (fresh.nsub == 5).all() and (fresh.ntot == 5).all()


def test_constant_acceleration_integrates_velocity_3d(cube):
    m = cube
    V = np.zeros((len(m.points), 3))
    A = np.tile([1.0, 2.0, -3.0], (len(m.points), 1))
    parts, x0, _ = transport3(m, V, A, 0.05, 4)
    assert np.abs(parts.v - [0.2, 0.4, -0.6]).max() < 1e-14
    assert np.array_equal(parts.x, x0)
    assert (parts.status == P.DONE).all()


def test_wall_clamps_and_open_face_gives_outflow_3d(cube):
    m = cube
    # one particle per cell at the cell centroid: push them all by -x 2 (through the wall x = 0)
    # and +x 2 (out through the open face x = 1) in one sub-step
    cell = np.arange(len(m.cells))
    x = m.points[m.cells].mean(axis=1)
    for U, st in (([-2.0, 0.0, 0.0], P.DONE), ([2.0, 0.0, 0.0], P.OUTFLOW)):
        V = np.tile(U, (len(m.points), 1))
        A = np.tile([0.0, 0.0, 5.0], (len(m.points), 1))
        parts = P.Particles(len(cell), x=x, v=np.zeros_like(x), cell=cell)
        assert parts.dim == 3
        parts.nsub[:] = 1
        parts.ntot[:] = 1
        taken, over = P.advect(parts.x, parts.v, parts.cell, parts.nsub, parts.ntot, 1.0,
                               parts.status, V, A, m.points, m.cells, m.bary, m.nbr, m.edge_kind, m.n_own_cells)
        assert taken == len(cell) and over == 0
        assert (parts.status == st).all()
        if st == P.DONE:
            # held just inside the wall x = 0 (coordinates >= 1e-6 renormalised), with the local V
            assert parts.x[:, 0].max() < 1e-5 and parts.x[:, 0].min() > 0
            lam = lam3(m, parts.cell, parts.x)
            assert lam.min() > 1e-7            # >= 1e-6 / (sum of the clipped coordinates)
            assert np.abs(parts.v - U).max() < 1e-14    # the acceleration dropped: v = V
        else:
            assert np.allclose(parts.x, x + U) and np.allclose(parts.v, [0.0, 0.0, 5.0])


def test_particle_held_at_a_wall_takes_the_boundary_rate_for_the_rest_of_the_step(cube):
    """Pushed through the wall x = 0 in the first of two sub-steps of 0.5: held there for the
    second with v = V + 0.5 * A_time (A_time = dV_D/dt), not the material acceleration A."""
    m = cube
    cell = np.arange(len(m.cells))
    x = m.points[m.cells].mean(axis=1)
    U = np.array([-4.0, 0.0, 0.0])
    V = np.tile(U, (len(m.points), 1))
    A = np.tile([0.0, 0.0, 5.0], (len(m.points), 1))
    A_time = np.tile([1.0, -2.0, 0.5], (len(m.points), 1))
    parts = P.Particles(len(cell), x=x, v=np.zeros_like(x), cell=cell)
    parts.nsub[:] = 2
    parts.ntot[:] = 2
    taken, _ = P.advect(parts.x, parts.v, parts.cell, parts.nsub, parts.ntot, 1.0, parts.status, V, A,
                        m.points, m.cells, m.bary, m.nbr, m.edge_kind, m.n_own_cells, A_time=A_time)
    assert taken == len(cell) and (parts.status == P.DONE).all() and (parts.nsub == 0).all()
    assert parts.x[:, 0].max() < 1e-5
    assert np.abs(parts.v - (U + 0.5 * A_time[0])).max() < 1e-13


def test_audit_3d(cube):
    m = cube
    nc = len(m.cells)
    parts = P.initial_particles(m, 2, np.zeros((len(m.points), 3)))
    bad, counts = P.audit(parts.x, parts.cell, m.bary, nc, 1e-9)
    assert bad == -1 and counts.sum() == len(parts) == 8 * nc and (counts == 2).all()
    parts.cell[10] = (parts.cell[10] + nc // 2) % nc     # a far cell: outside it
    parts.cell[20] = nc                                  # not an owned cell
    bad, counts = P.audit(parts.x, parts.cell, m.bary, nc, 1e-9)
    assert bad == 10 and counts.sum() == 8 * nc - 1
    assert P.audit(parts.x[11:], parts.cell[11:], m.bary, nc, 1e-9)[0] == 20 - 11


def test_interpolate_linear_field_3d(cube):
    m = cube
    B = np.array([[1.0, 2.0, -1.0], [0.5, -3.0, 2.0], [4.0, 0.0, 1.5]])
    c0 = np.array([0.25, -1.0, 2.0])
    f = c0 + m.points @ B.T
    parts = P.initial_particles(m, 4, np.zeros((len(m.points), 3)))
    out = np.empty_like(parts.x)
    P.interpolate(f, parts.x, parts.cell, m.cells, m.bary, out)
    assert np.abs(out - (c0 + parts.x @ B.T)).max() < 1e-13
    # and its value at one hand-made point: the centroid of cell 0
    xc = m.points[m.cells[0]].mean(axis=0)
    P.interpolate(f, xc[None], np.array([0]), m.cells, m.bary, out[:1])
    assert np.allclose(out[0], f[m.cells[0]].mean(axis=0), rtol=0, atol=1e-14)


def test_backtrack_uniform_field_3d(cube):
    m = cube
    V = np.tile([0.5, 0.2, -0.1], (len(m.points), 1))
    A = np.tile([0.5, -1.0, 2.0], (len(m.points), 1))
    node_cell = np.zeros(len(m.points), dtype=np.int64)
    node_cell[m.cells.ravel()] = np.repeat(np.arange(len(m.cells)), 4)
    node_h = np.full(len(m.points), np.inf)
    np.minimum.at(node_h, m.cells.ravel(), np.repeat(m.h, 4))
    interior = np.flatnonzero((np.abs(m.points - 0.5) < 0.4).all(axis=1))
    assert len(interior) == 8
    out = np.full((len(m.points), 3), np.nan)
    failed = P.backtrack(interior, node_cell, V, A, 0.4, 0.25, 50, m.points, m.cells, m.bary,
                         m.h, m.nbr, m.edge_kind, node_h, out)
    assert failed == 0
    assert np.abs(out[interior] - [0.2, -0.4, 0.8]).max() < 1e-13
    assert np.isnan(np.delete(out, interior, axis=0)).all()
    # a path into the wall x = 0 ends clamped there: a linear V = (x, 0, 0) brings V(x_d) - V(x_i)
    V2 = np.zeros_like(V)
    V2[:, 0] = 1.0 + m.points[:, 0]
    out2 = np.full((len(m.points), 3), np.nan)
    node = int(np.flatnonzero(np.all(np.isclose(m.points, [1 / 3, 1 / 3, 1 / 3]), axis=1))[0])
    assert P.backtrack(np.array([node]), node_cell, V2, 0 * A, 5.0, 0.25, 50, m.points, m.cells,
                       m.bary, m.h, m.nbr, m.edge_kind, node_h, out2) == 0
    assert out2[node, 0] == pytest.approx(1.0 - 4 / 3, abs=1e-5) and out2[node, 1:] == pytest.approx(0)


def test_particles_dimension():
    p = P.Particles(3, dim=3)
    assert p.x.shape == (3, 3) and p.v.shape == (3, 3)
    q = P.Particles(2, x=np.ones((2, 3)), pid=[5, 6])
    assert q.dim == 3 and q.v.shape == (2, 3)
    p.extend(q)
    assert len(p) == 5 and np.array_equal(p.pid, [0, 0, 0, 5, 6]) and p.x[3:].sum() == 6
    p.extend(P.Particles())               # nothing to add: any dimension
    assert len(p) == 5
    with pytest.raises(ValueError):
        p.extend(P.Particles(1))
    p.keep(p.pid > 0)
    assert np.array_equal(p.pid, [5, 6]) and p.x.shape == (2, 3)
    assert P.Particles().dim == 2 and P.Particles(4).x.shape == (4, 2)


def test_generic_advect_agrees_with_the_triangle_kernel(cavity):
    """2D runs the unrolled kernel; the generic one gives the same paths (to rounding)."""
    m = cavity
    xc = m.points - 0.5
    V = np.stack([-xc[:, 1], xc[:, 0]], 1) + [0.3, 0.1]
    A = np.stack([np.sin(3 * m.points[:, 0]), m.points[:, 1]], 1)
    kind = np.where(m.edge_bnd >= 0, np.where(m.points[m.cells][:, :, 0].mean(1)[:, None] > 0.5, OPEN,
                                              WALL), -1).astype(EDGE_KIND)
    res = []
    for kernel in (P._advect_tri, lambda *a: P._advect(*a, P.DIM[2])):
        parts = P.initial_particles(m, 2, V)
        P.substeps(parts.x, parts.cell, V, 0.3, 0.25, 50, m.points, m.cells, m.bary, m.h,
                   parts.nsub, parts.ntot)
        parts.status[:] = P.ACTIVE
        forms = P.cell_forms(np.hstack([V, A]), m.cells, m.bary)
        r = kernel(parts.x, parts.v, parts.cell, parts.nsub, parts.ntot, 0.3, parts.status, forms, V,
                   0.5 * A, m.points, m.cells, m.bary, m.nbr, kind, m.n_own_cells)
        res.append((r, parts))
    (r1, p1), (r2, p2) = res
    assert r1 == r2 and r1[0] > len(p1)
    assert np.array_equal(p1.status, p2.status) and np.array_equal(p1.cell, p2.cell)
    assert (p1.status == P.OUTFLOW).sum() > 0 and (p1.status == P.DONE).sum() > 0
    assert np.abs(p1.x - p2.x).max() < 1e-13 and np.abs(p1.v - p2.v).max() < 1e-13


def test_particle_fields_are_compact():
    """32-bit local cells, 16-bit sub-step counts (left and of the whole step), an 8-bit
    status: 49 bytes a particle in 2D (2 x 8 position, 2 x 8 velocity, 8 id, 4 + 2 + 2 + 1),
    65 in 3D; the migration record keeps the global cell and id in 64 bits (53 and 69 bytes)."""
    from pfem2mpi.migration import wire
    for d, size, msg in ((2, 49, 53), (3, 65, 69)):
        p = P.Particles(10, dim=d)
        assert sum(getattr(p, k).nbytes for k in P.FIELDS) == 10 * size
        assert wire(d).itemsize == msg
    p = P.Particles(3, cell=np.array([0, 2 ** 31 - 1, 5], dtype=np.int64))
    assert p.cell.dtype == np.int32 and p.cell[1] == 2 ** 31 - 1 and p.status.dtype == np.int8
    assert p.nsub.dtype == p.ntot.dtype == np.int16
    assert P.MAX_SUBSTEPS == np.iinfo(P.FIELDS["nsub"][0]).max    # config's bound fits the counters


def test_cell_forms_are_the_p1_interpolant():
    """cell_forms: F(x) = C[c, a, 0] + C[c, a, 1:] . x reproduces the nodal values at the
    vertices of each cell (a hand-made triangle and tetrahedron, and a linear field exactly)."""
    tri = np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 1.0]])
    tet = np.array([[0.0, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 0.5]])
    from pfem2mpi.simplex import cell_geometry
    for pts in (tri, tet):
        d = pts.shape[1]
        cells = np.arange(d + 1)[None, :]
        _, bary, _, _ = cell_geometry(pts, cells)
        F = np.column_stack([pts @ np.arange(1, d + 1) + 3.0, np.arange(d + 1.0) ** 2])
        C = P.cell_forms(F, cells, bary)
        assert C.shape == (1, 2, d + 1)
        # the linear field 3 + x + 2 y (+ 3 z): C = (3, 1, 2, (3))
        assert np.allclose(C[0, 0], [3.0, *np.arange(1, d + 1)], atol=1e-14)
        at_vertices = C[0, :, 0][None, :] + pts @ C[0, :, 1:].T
        assert np.allclose(at_vertices, F, atol=1e-13)
    # the triangle's second field 0, 1, 4 at (0,0), (2,0), (0,1): 0 + x / 2 + 4 y
    C = P.cell_forms(np.array([[0.0], [1.0], [4.0]]), np.array([[0, 1, 2]]),
                     cell_geometry(tri, np.array([[0, 1, 2]]))[1])
    assert np.allclose(C[0, 0], [0.0, 0.5, 4.0], atol=1e-14)


def test_warmup_3d():
    """run(dim=3) compiles the kernels for D = DIM[3] (a 3-tuple: the last argument's type)."""
    from pfem2mpi._warmup import run
    run(dim=3)
    from pfem2mpi.projection import _moments
    for k in (P._advect, P._substeps, P._interpolate, P._backtrack_start, P._backtrack_paths,
              P._audit, P._subelement, P._reseed_plan, P._cell_forms, P._correct, _moments):
        assert 3 in [sig[-1].count for sig in k.signatures], k


def test_migration_wait_is_the_slowest_ranks_integration_time_minus_ones_own(monkeypatch):
    """Migrator.run's wait estimate, on a stub communicator and clock (hand-computed): round 1
    this rank integrates 0.3 s and sends 5 particles while the other rank integrates 0.5 s; round
    2 it takes 0.4 s against the other's 0.1 s and nobody sends.  The wait is 0.2 s (round 1
    only), the exchange seconds the two exchanges (0.01 s each) plus that wait, two rounds."""
    from mpi4py import MPI
    from pfem2mpi import migration

    clock = [0.0]
    monkeypatch.setattr(migration.time, "perf_counter", lambda: clock[0])
    own = iter([(0.3, 5), (0.4, 0)])
    other = iter([(0.5, 2.0), (0.1, 0.0)])
    sent = []

    class Comm:
        def Allreduce(self, _inplace, buf, op):
            assert op == MPI.MAX
            t_other, s_other = next(other)
            clock[0] += max(t_other - buf[1], 0.0)         # waits for the slower rank
            buf[:] = np.maximum(buf, [s_other, t_other])

    m = migration.Migrator.__new__(migration.Migrator)
    m.comm, m.seconds, m.wait_seconds, m.rounds_total = Comm(), 0.0, 0.0, 0

    def integrate(parts):
        dt, n = next(own)
        clock[0] += dt
        sent.append(n)

    def exchange(parts):
        clock[0] += 0.01
        return sent[-1]

    m.exchange = exchange
    assert m.run(None, integrate) == 2
    assert m.wait_seconds == pytest.approx(0.2, abs=1e-12)
    assert m.seconds == pytest.approx(0.22, abs=1e-12)
    assert m.rounds_total == 2


def test_state_snapshot_reuses_its_buffers_and_restores():
    """State.snapshot(into=previous) copies into the previous snapshot's buffers (no new
    allocation while they are large enough); restore brings back exactly the copied state, in
    the fields a checkpoint writes (the per-step ones, nsub, ntot and status, are not kept)."""
    from types import SimpleNamespace
    from pfem2mpi.solver import State
    rng = np.random.default_rng(3)
    n = 50
    parts = P.Particles(n, x=rng.random((n, 2)), v=rng.random((n, 2)), pid=np.arange(n),
                        cell=np.arange(n) % 7, nsub=np.ones(n), ntot=np.full(n, 2),
                        status=np.zeros(n))
    s = State(V=SimpleNamespace(a=rng.random((9, 2))), p=SimpleNamespace(a=rng.random((9, 1))),
              parts=parts, t=0.5, step=3)
    first = s.snapshot()
    s.parts.keep(np.arange(n) % 5 != 0)           # 40 left, then changed
    s.parts.x[:] += 1.0
    s.V.a[:] *= 2.0
    s.step, s.t = 4, 0.6
    second = s.snapshot(first)
    assert set(first["buf"]) == {"V", "p", "x", "v", "pid", "cell"}
    assert all(second["buf"][k] is first["buf"][k] for k in first["buf"])  # the same buffers
    assert len(second["parts"]["x"]) == 40 and second["parts"]["x"].base is first["buf"]["x"]
    x4, v4, V4 = s.parts.x.copy(), s.parts.v.copy(), s.V.a.copy()
    pid4, cell4 = s.parts.pid.copy(), s.parts.cell.copy()
    s.parts.x[:] = -1.0
    s.V.a[:] = 0.0
    s.step = 99
    s.restore(second)
    assert len(s.parts) == 40 and s.step == 4 and s.t == 0.6
    assert np.array_equal(s.parts.x, x4) and np.array_equal(s.parts.v, v4)
    assert np.array_equal(s.parts.pid, pid4) and np.array_equal(s.parts.cell, cell4)
    assert np.array_equal(s.V.a, V4)
    # a larger set than the buffers hold gets new ones
    big = P.Particles(80, x=rng.random((80, 2)), v=rng.random((80, 2)), pid=np.arange(80),
                      cell=np.zeros(80), nsub=np.ones(80), ntot=np.ones(80), status=np.zeros(80))
    s.parts = big
    third = s.snapshot(second)
    assert len(third["parts"]["pid"]) == 80 and np.array_equal(third["parts"]["pid"], np.arange(80))


def test_reserve_keeps_the_particles_and_room_to_grow():
    """Particles.reserve(n): every buffer holds at least n, with 25% more room; the particles and
    their views are unchanged, and extending within the room allocates nothing."""
    from pfem2mpi.particles import FIELDS, Particles
    p = Particles(100, dim=3, x=np.arange(300.0).reshape(100, 3), pid=np.arange(100))
    p.reserve(101)
    assert all(len(b) == int(1.25 * 101) + 64 for b in p._buf.values())
    assert len(p) == 100 and p.x[99, 2] == 299.0 and p.pid[42] == 42
    assert all(getattr(p, k).base is p._buf[k] for k in FIELDS)
    before = {k: id(b) for k, b in p._buf.items()}
    p.extend(Particles(50, dim=3, pid=np.arange(100, 150)))
    assert {k: id(b) for k, b in p._buf.items()} == before
    assert len(p) == 150 and p.pid[149] == 149 and p.x[99, 2] == 299.0


def test_correct_is_flip_then_the_pic_blend(cavity):
    """P.correct: v += corr(x_p), then v = (1 - alpha) v + alpha V(x_p), in one pass; by hand at
    a cell's centroid and bit for bit the same as the three steps done apart."""
    m = cavity
    c = m.cells[5]
    xc = m.points[c].mean(axis=0)
    corr = np.zeros((len(m.points), 2))
    corr[c] = [[0.3, 0.0], [0.0, 0.6], [0.9, -0.3]]          # mean (0.4, 0.1)
    V = np.zeros_like(corr)
    V[c] = [[1.0, 2.0], [1.0, 2.0], [4.0, 2.0]]              # mean (2.0, 2.0)
    v = np.array([[1.0, -1.0]])
    P.correct(corr, V, 0.25, xc[None], np.array([5]), m.cells, m.bary, v)
    # (1 + 0.4, -1 + 0.1) 0.75 + 0.25 (2, 2) = (1.55, -0.175)
    assert np.allclose(v[0], [1.55, -0.175], rtol=0, atol=1e-14)
    v = np.array([[1.0, -1.0]])
    P.correct(corr, V, 0.0, xc[None], np.array([5]), m.cells, m.bary, v)
    assert np.allclose(v[0], [1.4, -0.9], rtol=0, atol=1e-14)
    parts = P.initial_particles(m, 2, np.zeros((len(m.points), 2)))
    rng = np.random.default_rng(2)
    corr, V = rng.normal(size=(2, len(m.points), 2))
    v0 = rng.normal(size=parts.x.shape)
    apart, f = v0.copy(), np.empty_like(v0)
    P.interpolate(corr, parts.x, parts.cell, m.cells, m.bary, f)
    apart += f
    P.interpolate(V, parts.x, parts.cell, m.cells, m.bary, f)
    apart *= 0.9
    f *= 0.1
    apart += f
    fused = v0.copy()
    P.correct(corr, V, 0.1, parts.x, parts.cell, m.cells, m.bary, fused)
    assert np.array_equal(apart, fused)


def test_substeps_with_the_departure_kick(cavity):
    """substeps(kick=G, coef=k) also does v -= k G(x_p): sub-step counts unchanged, and by hand
    at a centroid."""
    m = cavity
    c = m.cells[7]
    xc = m.points[c].mean(axis=0)
    V = np.zeros((len(m.points), 2))
    V[c] = [[1.0, 0.0], [2.0, 0.0], [3.0, 0.0]]              # |V| = 2 at the centroid
    G = np.zeros_like(V)
    G[c] = [[0.0, 3.0], [0.0, 3.0], [6.0, 0.0]]              # mean (2, 2)
    nsub, ntot = np.zeros(1, dtype=np.int16), np.zeros(1, dtype=np.int16)
    v = np.array([[1.0, 1.0]])
    dt = 0.6 * m.h[7]                                        # local CFL 1.2: 5 sub-steps of 0.25
    P.substeps(xc[None], np.array([7]), V, dt, 0.25, 50, m.points, m.cells, m.bary, m.h, nsub,
               ntot, v=v, kick=G, coef=0.5)
    assert nsub[0] == 5 and ntot[0] == 5
    assert np.allclose(v[0], [0.0, 0.0], rtol=0, atol=1e-14)
    # a whole set: the same bits as interpolate-then-subtract, the sub-steps as without the kick
    parts = P.initial_particles(m, 2, np.zeros((len(m.points), 2)))
    rng = np.random.default_rng(6)
    V, G = rng.normal(size=(2, len(m.points), 2))
    v0 = rng.normal(size=parts.x.shape)
    n0, d0 = np.zeros(len(parts), np.int16), np.zeros(len(parts), np.int16)
    P.substeps(parts.x, parts.cell, V, 0.05, 0.25, 50, m.points, m.cells, m.bary, m.h, n0, d0)
    g = np.empty_like(v0)
    P.interpolate(G, parts.x, parts.cell, m.cells, m.bary, g)
    want = v0 - 0.3 * g
    v, n1, d1 = v0.copy(), np.zeros_like(n0), np.zeros_like(d0)
    P.substeps(parts.x, parts.cell, V, 0.05, 0.25, 50, m.points, m.cells, m.bary, m.h, n1, d1,
               v=v, kick=G, coef=0.3)
    assert np.array_equal(v, want) and np.array_equal(n0, n1) and np.array_equal(d0, d1)
    assert n0.max() > 1


def test_substeps_for_triangles_equal_the_generic_kernel(cavity):
    """_substeps_tri (what substeps runs in 2D) gives the generic _substeps's counts and kicked
    velocities bit for bit, at sub-step counts from 1 to max_sub."""
    m = cavity
    parts = P.initial_particles(m, 3, np.zeros((len(m.points), 2)))
    rng = np.random.default_rng(11)
    V, G = 3.0 * rng.normal(size=(2, len(m.points), 2))
    v0 = rng.normal(size=parts.x.shape)
    out = []
    for kernel in ("tri", "generic"):
        v, n, t = v0.copy(), np.zeros(len(parts), np.int16), np.zeros(len(parts), np.int16)
        if kernel == "tri":
            P._substeps_tri(parts.x, parts.cell, V, 0.07, 0.25, 9, m.cells, m.bary, m.h, n, t, v,
                            G, 0.3)
        else:
            P._substeps(parts.x, parts.cell, V, 0.07, 0.25, 9, m.points, m.cells, m.bary, m.h, n,
                        t, v, G, 0.3, P.DIM[2])
        out.append((v, n, t))
    (va, na, ta), (vb, nb, tb) = out
    assert np.array_equal(va, vb) and np.array_equal(na, nb) and np.array_equal(ta, tb)
    assert na.min() == 1 and na.max() == 9 and not np.array_equal(va, v0)


def test_sort_is_by_cell_then_id():
    """Particles.sort: the order of np.lexsort((pid, cell)) (a counting sort over the cells, each
    cell's particles by id), every field moved with its particle."""
    rng = np.random.default_rng(4)
    n, nc = 5000, 300
    cell = rng.integers(0, nc, n).astype(np.int32)
    pid = rng.permutation(3 * n)[:n]
    parts = P.Particles(n, x=rng.normal(size=(n, 2)), v=rng.normal(size=(n, 2)), pid=pid,
                        cell=cell, ntot=rng.integers(1, 9, n), nsub=rng.integers(0, 9, n),
                        status=rng.integers(0, 5, n))
    order = np.lexsort((pid, cell))
    want = {k: getattr(parts, k)[order].copy() for k in P.FIELDS}
    parts.sort()
    for k in P.FIELDS:
        assert np.array_equal(getattr(parts, k), want[k]), k
    # by hand: cells (1, 0, 1, 0), ids (7, 9, 3, 2) -> (0: 2, 9), (1: 3, 7)
    few = P.Particles(4, pid=[7, 9, 3, 2], cell=[1, 0, 1, 0])
    few.sort()
    assert few.pid.tolist() == [2, 9, 3, 7] and few.cell.tolist() == [0, 0, 1, 1]
    few.cell[0] = -1
    with pytest.raises(ValueError):
        few.sort()


def test_reseed_reports_the_first_stray_particle(cavity):
    """reseed's pass is the step's audit: a particle outside its cell (or in a cell the rank does
    not own) is reported as (id, position, cell), kept, and not counted."""
    m = cavity
    nc = m.n_own_cells
    parts = P.initial_particles(m, 2, np.zeros((len(m.points), 2)))
    far = (parts.cell[10] + nc // 2) % nc
    parts.cell[10] = far                                 # a far cell: outside it
    parts.cell[20] = nc                                  # not an owned cell
    pid10, x10 = int(parts.pid[10]), parts.x[10].copy()
    n = len(parts)
    r = P.reseed(m, parts, 1, 3, step=1, V=np.zeros((len(m.points), 2)))
    assert r.stray[0] == pid10 and np.array_equal(r.stray[1], x10) and r.stray[2] == far
    assert r.deleted == 0 and len(parts) == n + r.added
    # particle 10 counted in its (wrong) cell's sub-element, particle 20 not at all (the two
    # sub-elements they left still hold one each: nothing seeded)
    assert r.added == 0 and r.counts.sum() == 6 * nc - 1


@pytest.mark.parametrize("frac", [0.0, 0.01, 0.5, 1.0])
def test_keep_mask_moves_runs_in_order(frac):
    """Particles.keep(mask) moves the kept runs to the front: every field as the boolean index
    would give it, for none / few / half / all removed, and for 0, 1 and 2 particles."""
    rng = np.random.default_rng(5)
    for n in (0, 1, 2, 1000):
        parts = P.Particles(n, x=rng.normal(size=(n, 3)), v=rng.normal(size=(n, 3)),
                            pid=np.arange(n), cell=rng.integers(0, 9, n), ntot=rng.integers(1, 9, n),
                            nsub=rng.integers(0, 9, n), status=rng.integers(0, 5, n))
        mask = rng.random(n) >= frac
        want = {k: getattr(parts, k)[mask].copy() for k in P.FIELDS}
        parts.keep(mask)
        assert len(parts) == int(mask.sum())
        for k in P.FIELDS:
            assert np.array_equal(getattr(parts, k), want[k]), (n, k)
    # buffers longer than the set, and runs longer than gaps of more than 64 values (the chunked
    # slices): remove 70, keep 500, remove 3, keep 200, ...
    n = 1500
    parts = P.Particles(n, dim=3, x=rng.normal(size=(n, 3)), v=rng.normal(size=(n, 3)),
                        pid=np.arange(n), cell=rng.integers(0, 9, n), ntot=rng.integers(1, 9, n),
                        nsub=rng.integers(0, 9, n), status=rng.integers(0, 5, n))
    parts.reserve(2 * n)
    assert len(parts._buf["x"]) > n
    mask = np.zeros(n, dtype=bool)
    mask[70:570] = mask[573:773] = mask[1000:1400] = mask[1401:1402] = True
    want = {k: getattr(parts, k)[mask].copy() for k in P.FIELDS}
    parts.keep(mask)
    for k in P.FIELDS:
        assert np.array_equal(getattr(parts, k), want[k]), k
    with pytest.raises(ValueError):
        parts.keep(np.ones(3, dtype=bool))


def test_every_numba_function_states_its_fastmath():
    """numba gives a function without its own fastmath flag the flag of whichever kernel compiles
    it first (and caches that), so the results of a kernel would depend on what ran before it:
    every numba function of the package (@njit / @jit, bare or called, also as numba.njit) says
    fastmath= or is inline="always" (the caller's flags); the streamline kernels (and their
    _affine) and the cell-by-cell operators are the fastmath ones, and the helpers they share
    with the strict kernels are strict."""
    import ast
    import pathlib

    def numba_name(dec):
        f = dec.func if isinstance(dec, ast.Call) else dec
        name = f.id if isinstance(f, ast.Name) else (f.attr if isinstance(f, ast.Attribute) else None)
        return name if name in ("njit", "jit") else None

    flags, modules = {}, set()
    for path in sorted(pathlib.Path(P.__file__).parent.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, ast.FunctionDef):
                continue
            for dec in node.decorator_list:
                if numba_name(dec) is None:
                    continue
                where = f"{path.name}: {node.name}"
                assert isinstance(dec, ast.Call), f"{where}: a bare @{numba_name(dec)}"
                kw = {k.arg: getattr(k.value, "value", None) for k in dec.keywords}
                assert "fastmath" in kw or kw.get("inline") == "always", where
                flags[node.name] = kw.get("fastmath", "inline")
                modules.add(path.name)
    assert {"particles.py", "cellops.py", "fem.py", "projection.py"} <= modules
    assert {k for k, v in flags.items() if v is True} == {
        "_advect", "_advect_tri", "_affine", "_viscous_tri", "_viscous_tet", "gradient_apply",
        "pressure_rhs_apply"}
    for shared in ("_lam", "_interp", "_walk", "_clamp"):      # also called by strict kernels
        assert flags[shared] is False, shared
