"""Tetrahedra through the shared code path: cell geometry, element matrices against hand-computed
values (reference and distorted tetrahedron), the 3D mesh reader, checks, neighbours across
faces, the Hilbert order, partition and ghost layer."""
import numpy as np
import pytest

from pfem2mpi import fem, simplex
from pfem2mpi.mesh import (INTERIOR, GlobalMesh, boundary_map, hilbert_key, metis_partition,
                           neighbours, orient, read_gmsh)
from pfem2mpi.parallel import RunError

from conftest import local_meshes

REF = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
# a distorted tetrahedron (positively oriented)
DIST = np.array([[0.1, -0.2, 0.05], [1.3, 0.1, -0.1], [0.2, 0.9, 0.3], [-0.1, 0.25, 1.2]])


def geom(p):
    vol, bary, grad, h = simplex.cell_geometry(p, np.array([[0, 1, 2, 3]]))
    return vol, bary, grad, h


def test_reference_tetrahedron_geometry():
    vol, bary, grad, h = geom(REF)
    assert vol[0] == pytest.approx(1 / 6)
    assert h[0] == pytest.approx(1.0)                     # (3! V)^(1/3)
    assert np.allclose(grad[0], [[-1, -1, -1], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    x = np.array([0.1, 0.2, 0.3])
    assert np.allclose(bary[0, :, 0] + bary[0, :, 1:] @ x, [0.4, 0.1, 0.2, 0.3])


def test_faces_are_opposite_their_vertex_and_point_out():
    F = simplex.FACES[3]
    for k in range(4):
        assert k not in F[k]
        a, b, c = REF[F[k]]
        n = np.cross(b - a, c - a)
        assert np.dot(n, a - REF[k]) > 0                  # away from the opposite vertex


def test_mass_reference_tetrahedron_by_hand():
    vol = np.array([1 / 6])
    M = fem.element_mass(vol, 4)[0]
    assert np.allclose(np.diag(M), 1 / 60) and M[0, 1] == pytest.approx(1 / 120)
    assert np.allclose(fem.element_lumped_mass(vol, 4)[0], [1 / 24] * 4)


def test_laplace_and_viscous_reference_tetrahedron_by_hand():
    vol, _, grad, _ = geom(REF)
    L = fem.element_laplace(vol, grad)[0]
    assert L[0, 0] == pytest.approx(0.5) and L[0, 1] == pytest.approx(-1 / 6)
    assert L[1, 1] == pytest.approx(1 / 6) and L[1, 2] == pytest.approx(0.0)
    K = fem.element_viscous(vol, grad, 2.0)[0]            # mu = 2, dofs (node, component)
    assert K.shape == (12, 12)
    # ((0,x),(0,x)) = mu V (|g0|^2 + g0x g0x) = 2/6 (3 + 1)
    assert K[0, 0] == pytest.approx(2 / 6 * 4)
    # ((1,y),(2,x)) = mu V (0 + g1x g2y) = 2/6;  ((1,x),(2,y)) = mu V g1y g2x = 0
    assert K[4, 6] == pytest.approx(2 / 6) and K[3, 7] == pytest.approx(0.0)
    assert np.allclose(K, K.T)


def test_distorted_tetrahedron_operators_are_exact_on_linear_fields():
    vol, _, grad, _ = geom(DIST)
    e = DIST[1:] - DIST[0]
    assert vol[0] == pytest.approx(np.linalg.det(e) / 6) and vol[0] > 0
    K = fem.element_viscous(vol, grad, 1.3)[0]
    # rigid translations and rotations have no strain: K annihilates them
    for mode in ([1, 0, 0], [0, 1, 0], [0, 0, 1]):
        assert np.abs(K @ np.tile(mode, 4)).max() < 1e-12
    for w in ([1, 0, 0], [0, 1, 0], [0, 0, 1]):
        rot = np.cross(w, DIST).ravel()
        assert np.abs(K @ rot).max() < 1e-12
    # G p = int N_i grad p = V/4 grad p for a linear p;  C u = int N_q div u = V/4 div u
    g = np.array([0.7, -1.1, 0.4])
    G = fem.element_gradient(vol, grad)[0]
    assert np.allclose(G @ (DIST @ g), np.tile(vol[0] / 4 * g, 4))
    A = np.array([[0.3, -0.2, 0.5], [0.1, 0.9, -0.4], [0.6, 0.2, -0.7]])    # u = A x, div u = 0.5
    u = (DIST @ A.T).ravel()
    assert np.allclose(fem.element_divergence(vol, grad)[0] @ u, vol[0] / 4 * 0.5)
    # the Laplacian of a linear field: int grad N_i . g
    L = fem.element_laplace(vol, grad)[0]
    assert np.allclose(L @ (DIST @ g), vol[0] * grad[0] @ g)
    # consistent mass against a degree-2 quadrature (the 4-point rule, exact for quadratics)
    a, b = 0.5854101966249685, 0.1381966011250105
    lam = np.full((4, 4), b) + np.eye(4) * (a - b)
    M_q = vol[0] / 4 * lam.T @ lam
    assert np.allclose(fem.element_mass(vol, 4)[0], M_q)
    S = fem.element_stab_projection(vol, grad, np.array([0.3]))[0]
    # int tau grad q . Pi for a constant Pi: tau V grad N_q . Pi
    Pi = np.array([0.2, 0.5, -0.3])
    assert np.allclose(S @ np.tile(Pi, 4), 0.3 * vol[0] * grad[0] @ Pi)


def _box_mesh(path, size=0.5, version=4.1, name_all=True):
    import gmsh
    gmsh.initialize(readConfigFiles=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add("box")
        gmsh.model.occ.addBox(0, 0, 0, 1, 0.5, 0.25)
        gmsh.model.occ.synchronize()
        surfs = [t for _, t in gmsh.model.getEntities(2)]
        gmsh.model.addPhysicalGroup(2, surfs[:1], 1)
        gmsh.model.setPhysicalName(2, 1, "inlet")
        gmsh.model.addPhysicalGroup(2, surfs[1:] if name_all else surfs[1:-1], 2)
        gmsh.model.setPhysicalName(2, 2, "walls")
        gmsh.model.addPhysicalGroup(3, [1], 3)
        gmsh.model.setPhysicalName(3, 3, "fluid")
        gmsh.option.setNumber("Mesh.MeshSizeMax", size)
        gmsh.option.setNumber("Mesh.MshFileVersion", version)
        gmsh.model.mesh.generate(3)
        gmsh.write(str(path))
    finally:
        gmsh.finalize()
    return str(path)


@pytest.fixture(scope="module")
def box_gm(tmp_path_factory):
    return read_gmsh(_box_mesh(tmp_path_factory.mktemp("box") / "box.msh", size=0.12))


@pytest.mark.parametrize("version", [2.2, 4.1])
def test_tetrahedral_file_is_read_as_3d(tmp_path, version):
    gm = read_gmsh(_box_mesh(tmp_path / "b.msh", version=version))
    assert gm.dim == 3 and gm.cells.shape[1] == 4 and gm.bedges.shape[1] == 3
    assert gm.names == ["inlet", "walls"]
    vol = simplex.signed_measure(gm.points[gm.cells])
    assert (vol > 0).all() and vol.sum() == pytest.approx(0.125, rel=1e-12)
    # boundary triangles cover the box's surface: 2 (0.5 + 0.25 + 0.125) = 1.75
    p = gm.points[gm.bedges]
    area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    assert area.sum() == pytest.approx(1.75, rel=1e-12)


def test_face_neighbours_and_boundary_map(box_gm):
    gm = box_gm
    nbr, faces = neighbours(gm.cells, len(gm.points))
    c, k = np.nonzero(nbr >= 0)
    o = nbr[c, k]
    # symmetric: o lists c across a face with the same three vertices
    back = (nbr[o] == c[:, None])
    assert back.sum(axis=1).min() == 1
    kk = np.argmax(back, axis=1)
    assert np.array_equal(faces[c, k], faces[o, kk])
    # every open face is a named boundary triangle, and the counts agree
    bnd = boundary_map(gm, nbr, faces)
    assert ((nbr == INTERIOR) == (bnd >= 0)).all()
    assert (nbr == INTERIOR).sum() == len(gm.bedges)
    assert np.bincount(bnd[bnd >= 0]).tolist() == np.bincount(gm.btag).tolist()


def test_unnamed_boundary_face_is_refused(tmp_path):
    gm = read_gmsh(_box_mesh(tmp_path / "b.msh", name_all=False))
    nbr, faces = neighbours(gm.cells, len(gm.points))
    with pytest.raises(RunError, match=r"boundary face\(s\) belong to no named physical group"):
        boundary_map(gm, nbr, faces)


def _two_tets(apex):
    pts = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0.2, 0.2, 1], apex])
    return GlobalMesh(pts, np.array([[0, 1, 2, 3], [0, 2, 1, 4]]), np.zeros((0, 3), dtype=np.int64),
                      np.zeros(0, dtype=np.int64), ["b"])


def test_inverted_and_degenerate_tetrahedra_are_refused():
    orient(_two_tets([0.3, 0.3, -1.0]))                    # on opposite sides of z = 0: fine
    with pytest.raises(RunError, match=r"inverted \(folded\) tetrahedron"):
        orient(_two_tets([0.3, 0.3, 0.5]))                 # both above the shared face
    with pytest.raises(RunError, match=r"degenerate \(zero-volume\) tetrahedron"):
        orient(_two_tets([0.3, 0.3, 0.0]))                 # flat


def test_fold_check_in_blocks_counts_every_folded_cell(monkeypatch):
    """mesh.check_folds runs in blocks of facet pairs: with one pair a block the message still
    counts both folded cells and names the first pair."""
    from pfem2mpi import mesh as M
    monkeypatch.setattr(M, "FOLD_CHUNK", 1)
    with pytest.raises(RunError, match=r"2 inverted \(folded\) tetrahedron\(s\): cells 0 and 1 "):
        orient(_two_tets([0.3, 0.3, 0.5]))


def test_negatively_oriented_tetrahedra_are_reordered():
    gm = _two_tets([0.3, 0.3, -1.0])
    gm.cells[0] = gm.cells[0][[1, 0, 2, 3]]
    orient(gm)
    assert (simplex.signed_measure(gm.points[gm.cells]) > 0).all()


def test_hilbert_key_3d_visits_a_grid_cell_by_cell():
    g = np.stack(np.meshgrid(*[np.arange(8)] * 3, indexing="ij"), axis=-1).reshape(-1, 3).astype(float)
    key = hilbert_key(g, bits=3)
    assert np.array_equal(np.sort(key), np.arange(512))
    path = g[np.argsort(key)]
    assert np.abs(np.diff(path, axis=0)).sum(axis=1).max() == 1.0


@pytest.mark.parametrize("nparts", [1, 2, 3])
def test_3d_local_meshes_cover_and_hold_every_cell_of_their_nodes(box_gm, nparts):
    gm = box_gm
    part = metis_partition(gm.cells, len(gm.points), nparts)
    assert np.bincount(part).max() / np.bincount(part).mean() < 1.1
    ms = local_meshes(gm, nparts)
    own = np.concatenate([m.cell_gid[:m.n_own_cells] for m in ms])
    assert np.array_equal(np.sort(own), np.arange(len(gm.cells)))
    for m in ms:
        assert m.dim == 3 and m.nbr.shape == (len(m.cells), 4)
        assert np.allclose(m.area, simplex.signed_measure(m.points[m.cells]))
        # every cell of the global mesh touching an owned node is local (complete matrix rows)
        owned = m.node_mid[:m.n_own_nodes]
        touching = np.flatnonzero(np.isin(gm.cells, owned).any(axis=1))
        assert np.isin(touching, m.cell_gid).all()
        assert np.allclose(m.points, gm.points[m.node_mid])
        assert np.array_equal(m.node_mid[m.cells], gm.cells[m.cell_gid])


def test_pressure_probes_interpolate_a_linear_field_exactly(box_gm, cavity_gm):
    from pfem2mpi.probes import PressureProbes
    for gm, pts in ((box_gm, [[0.45, 0.2, 0.205], [0.55, 0.2, 0.105]]), (cavity_gm, [[0.3, 0.7], [0.5, 0.5]])):
        m = local_meshes(gm, 1)[0]
        g = np.arange(1, m.dim + 1) * 0.5
        pr = PressureProbes(m, pts)
        assert np.allclose(pr.values(m.points @ g), np.array(pts) @ g, atol=1e-12)
    with pytest.raises(RunError, match=r"pressure_points\[1\] = \(2, 0.2, 0.1\) lies outside the mesh"):
        PressureProbes(local_meshes(box_gm, 1)[0], [[0.1, 0.1, 0.1], [2.0, 0.2, 0.1]])
    with pytest.raises(RunError, match=r"has 2 coordinates; the mesh is 3D"):
        PressureProbes(local_meshes(box_gm, 1)[0], [[0.1, 0.1]])


def test_3d_pressure_system_above_the_threshold_is_cg_gamg_and_agrees_with_cholesky(box_gm, monkeypatch):
    """fem.constant_solver: LU up to DIRECT_MAX_ROWS rows, CG + GAMG above (measured choice);
    both solve the Dirichlet-lifted Laplacian + stabilisation system to rtol 1e-10."""
    from mpi4py import MPI
    from petsc4py import PETSc
    (m,) = local_meshes(box_gm, 1)

    def pres(sl):
        le = fem.element_laplace(m.area[sl], m.grad[sl])
        return 0.05 * le + 0.01 * le
    fixed = m.points[:, 0] > 1 - 1e-12                      # p = 0 at x = 1
    A = fem.assemble(m, pres, 1, 1, fixed, fixed)
    b = PETSc.Vec().createWithArray(np.where(fixed, 0.0, m.points[:, 1] - 0.1), comm=MPI.COMM_SELF)
    x = {}
    for limit in (10 ** 9, 0):
        monkeypatch.setitem(fem.DIRECT_MAX_ROWS["p_"], 3, limit)
        ksp = fem.constant_solver(MPI.COMM_SELF, A, "p_", 3)
        kind = (ksp.getType(), ksp.getPC().getType())
        x[kind] = b.duplicate()
        ksp.solve(b, x[kind])
        assert ksp.getConvergedReason() > 0
        ksp.destroy()
    assert set(x) == {("preonly", "cholesky"), ("cg", "gamg")}
    assert not PETSc.Options().hasName("p_ksp_type")    # the default choice is not left behind
    direct, it = x[("preonly", "cholesky")].getArray(), x[("cg", "gamg")].getArray()
    assert len(direct) > 200 and np.abs(direct).max() > 1.0
    assert np.abs(direct - it).max() <= 1e-8 * np.abs(direct).max()
