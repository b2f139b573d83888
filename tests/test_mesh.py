"""Mesh reading, METIS partition and the per-rank local meshes with their ghost layer."""
import os

import numpy as np
import pytest

from pfem2mpi.mesh import HALO, INTERIOR, hilbert_key, metis_partition, read_gmsh
from pfem2mpi.parallel import RunError

from conftest import ROOT, local_meshes


def test_boundary_names_and_areas(dfg_gm):
    gm = dfg_gm
    assert set(gm.names) == {"inlet", "outlet", "walls", "cylinder"}
    p = gm.points[gm.cells]
    a2 = (p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1]) - (p[:, 2, 0] - p[:, 0, 0]) * (p[:, 1, 1] - p[:, 0, 1])
    assert (a2 > 0).all()                                  # counter-clockwise
    assert 0.5 * a2.sum() == pytest.approx(2.2 * 0.41 - np.pi * 0.05 ** 2, rel=2e-3)
    inlet = gm.bedges[gm.btag == gm.names.index("inlet")]
    assert np.allclose(gm.points[inlet][..., 0], 0.0)


@pytest.mark.parametrize("nparts", [2, 3, 4])
def test_metis_partition_is_balanced(dfg_gm, nparts):
    part = metis_partition(dfg_gm.cells, len(dfg_gm.points), nparts)
    counts = np.bincount(part)
    assert len(counts) == nparts
    assert counts.max() / counts.mean() < 1.1


@pytest.mark.parametrize("nparts", [2, 3])
def test_two_constraint_partition_balances_cells_and_substeps(dfg_gm, nparts):
    # sub-steps concentrated near the cylinder (as U dt / h): a single weight could balance
    # their sum only with unequal cell counts; the two-constraint partition balances both
    gm = dfg_gm
    c = gm.points[gm.cells].mean(axis=1)
    nsub = np.ceil(20.0 / (1.0 + 40.0 * np.hypot(c[:, 0] - 0.2, c[:, 1] - 0.2))).astype(np.int64)
    part = metis_partition(gm.cells, len(gm.points), nparts, np.stack([np.ones_like(nsub), nsub], 1))
    cells = np.bincount(part, minlength=nparts)
    sub = np.bincount(part, weights=nsub, minlength=nparts)
    assert cells.max() / cells.mean() < 1.03
    assert sub.max() / sub.mean() < 1.03
    assert nsub.max() / nsub.min() >= 5             # the weights really are uneven


@pytest.mark.parametrize("nparts", [1, 2, 3])
def test_local_meshes_cover_and_overlap(dfg_gm, nparts):
    gm = dfg_gm
    ms = local_meshes(gm, nparts)
    own = np.concatenate([m.cell_gid[:m.n_own_cells] for m in ms])
    assert np.array_equal(np.sort(own), np.arange(len(gm.cells)))       # a partition of the cells
    owned_nodes = np.concatenate([m.node_gid[:m.n_own_nodes] for m in ms])
    assert np.array_equal(np.sort(owned_nodes), np.arange(len(gm.points)))
    start = 0
    for r, m in enumerate(ms):
        assert m.node_range == (start, start + m.n_own_nodes)              # contiguous PETSc rows
        assert np.array_equal(m.node_gid[:m.n_own_nodes], np.arange(*m.node_range))
        start += m.n_own_nodes
        # local cells refer to the same mesh nodes as the global mesh
        assert np.array_equal(m.node_mid[m.cells], gm.cells[m.cell_gid])
        assert np.allclose(m.points, gm.points[m.node_mid])
        # every cell touching an owned node is local (rows are assembled completely)
        owned_mid = m.node_mid[:m.n_own_nodes]
        touching = np.flatnonzero(np.isin(gm.cells, owned_mid).any(axis=1))
        assert np.isin(touching, m.cell_gid).all()
        # neighbours: -2 only from ghost cells, symmetric among local cells
        assert not (m.nbr[:m.n_own_cells] == HALO).any()
        c, k = np.nonzero(m.nbr >= 0)
        assert all(c[i] in m.nbr[m.nbr[c[i], k[i]]] for i in range(0, len(c), 7))
        assert ((m.edge_bnd >= 0) == (m.nbr == INTERIOR)).all()
        assert (m.cell_owner[:m.n_own_cells] == r).all()
        assert (m.cell_owner[m.n_own_cells:] != r).all()


def test_hilbert_key_visits_a_grid_cell_by_cell():
    # on an 8 x 8 grid the curve is a permutation whose consecutive points are grid neighbours
    i, j = np.meshgrid(np.arange(8), np.arange(8), indexing="ij")
    xy = np.stack([i.ravel(), j.ravel()], axis=1).astype(float)
    key = hilbert_key(xy, bits=3)
    assert np.array_equal(np.sort(key), np.arange(64))
    path = xy[np.argsort(key)]
    assert np.abs(np.diff(path, axis=0)).sum(axis=1).max() == 1.0
    assert np.array_equal(path[0], [0, 0]) and np.array_equal(path[-1], [7, 0])


@pytest.mark.parametrize("nparts", [1, 2])
def test_local_cells_and_nodes_are_in_locality_order(dfg_gm, nparts):
    # neighbouring cells (and the nodes of a cell) are close in the local numbering: the
    # median index distance is a few entries, against thousands in the gmsh file's order
    for m in local_meshes(dfg_gm, nparts):
        c = np.repeat(np.arange(len(m.nbr)), 3).reshape(-1, 3)
        ok = m.nbr >= 0
        assert np.median(np.abs(m.nbr[ok] - c[ok])) <= 10
        own = m.cells[:m.n_own_cells]
        assert np.median(own.max(axis=1) - own.min(axis=1)) <= 20
        assert np.all(np.diff(m.node_gid[:m.n_own_nodes]) == 1)        # PETSc rows follow the same order


def test_missing_mesh_file_is_a_clear_error(tmp_path):
    with pytest.raises(RunError, match="does not exist"):
        read_gmsh(str(tmp_path / "nope.msh"))


def test_mesh_without_physical_names_is_rejected(tmp_path):
    import gmsh
    path = str(tmp_path / "plain.msh")
    gmsh.initialize(readConfigFiles=False)
    gmsh.option.setNumber("General.Terminal", 0)
    gmsh.model.add("plain")
    gmsh.model.occ.addRectangle(0, 0, 0, 1, 1)
    gmsh.model.occ.synchronize()
    gmsh.option.setNumber("Mesh.MeshSizeMax", 0.3)
    gmsh.option.setNumber("Mesh.SaveAll", 1)
    gmsh.model.mesh.generate(2)
    gmsh.write(path)
    gmsh.finalize()
    with pytest.raises(RunError, match="physical"):
        read_gmsh(path)


def test_mesh_with_more_boundaries_than_the_bit_masks_hold_is_rejected(tmp_path):
    """64 named boundary curves (the node masks hold 63): one clear error, not a wrapped bit."""
    import gmsh
    path = str(tmp_path / "many.msh")
    gmsh.initialize(readConfigFiles=False)
    gmsh.option.setNumber("General.Terminal", 0)
    gmsh.model.add("many")
    n = 64
    pts = [gmsh.model.geo.addPoint(np.cos(2 * np.pi * i / n), np.sin(2 * np.pi * i / n), 0, 0.2)
           for i in range(n)]
    lines = [gmsh.model.geo.addLine(pts[i], pts[(i + 1) % n]) for i in range(n)]
    gmsh.model.geo.addPlaneSurface([gmsh.model.geo.addCurveLoop(lines)])
    gmsh.model.geo.synchronize()
    for i, ln in enumerate(lines):
        gmsh.model.setPhysicalName(1, gmsh.model.addPhysicalGroup(1, [ln]), f"side{i}")
    gmsh.model.addPhysicalGroup(2, [1])
    gmsh.model.mesh.generate(2)
    gmsh.write(path)
    gmsh.finalize()
    with pytest.raises(RunError, match="names 64 physical curve groups; at most 63 boundaries"):
        read_gmsh(path)


@pytest.mark.parametrize("version", [2.2, 4.1])
def test_msh_versions_keep_boundary_names(tmp_path, version):
    """gmsh 2.2 and 4.1 files give the same mesh and the same named boundaries."""
    import gmsh
    from pfem2mpi import geometry
    src = str(tmp_path / "cav.msh")
    geometry.generate("cavity", {"size": 0.2}, src)
    out = str(tmp_path / f"cav-{version}.msh")
    gmsh.initialize(readConfigFiles=False)
    gmsh.option.setNumber("General.Terminal", 0)
    gmsh.open(src)
    gmsh.option.setNumber("Mesh.MshFileVersion", version)
    gmsh.write(out)
    gmsh.finalize()
    a, b = read_gmsh(src), read_gmsh(out)
    assert open(out).read().splitlines()[1].startswith(str(version))
    assert sorted(b.names) == ["lid", "walls"]
    assert len(b.cells) == len(a.cells) and np.allclose(np.sort(b.points, 0), np.sort(a.points, 0))
    lid = b.bedges[b.btag == b.names.index("lid")]
    assert np.allclose(b.points[lid][..., 1], 1.0)


def test_cell_work_follows_a_given_velocity(dfg_gm):
    # with the nodal velocity of a (checkpointed) flow, the sub-step estimate follows the local
    # speed: zero velocity in the left half means one sub-step there, U dt / (C h) elsewhere
    from pfem2mpi.config import load_case
    from pfem2mpi.mesh import cell_work
    gm = dfg_gm
    case = load_case(os.path.join(ROOT, "cases", "dfg_2d2.toml"))
    V = np.zeros((len(gm.points), 2))
    V[:, 0] = np.where(gm.points[:, 0] > 1.1, 1.5, 0.0)
    w = cell_work(gm, case, V)
    x = gm.points[gm.cells][:, :, 0]
    left, right = (x < 1.1).all(axis=1), (x > 1.1).all(axis=1)
    assert np.all(w[left, 1] == 1) and np.all(w[:, 0] == 1)
    h = np.sqrt(2 * np.abs(np.cross(gm.points[gm.cells[:, 1]] - gm.points[gm.cells[:, 0]],
                                    gm.points[gm.cells[:, 2]] - gm.points[gm.cells[:, 0]])) / 2)
    pc = case["particles"]
    expect = np.clip(np.ceil(1.5 * case["time"]["dt"] / (pc["substep_courant"] * h)), 1, pc["max_substeps"])
    assert np.array_equal(w[right, 1], expect[right])
    uniform = cell_work(gm, case)            # no velocity: the largest speed everywhere
    assert uniform[left, 1].sum() > w[left, 1].sum()


def test_cell_work_with_particle_counts_weights_the_particle_stages(dfg_gm):
    """A restart's particles per cell (counts) give three constraints: 1 per cell (the FEM
    stages), the count (the per-particle stages) and count x sub-steps (the streamlines)."""
    from pfem2mpi.config import load_case
    from pfem2mpi.mesh import cell_work
    gm = dfg_gm
    case = load_case(os.path.join(ROOT, "cases", "dfg_2d2.toml"), ["time.dt=0.05"])
    V = np.zeros((len(gm.points), 2))
    V[:, 0] = np.where(gm.points[:, 0] > 1.1, 1.5, 0.0)
    counts = np.arange(len(gm.cells)) % 7
    w = cell_work(gm, case, V, counts)
    two = cell_work(gm, case, V)
    assert w.shape == (len(gm.cells), 3)
    assert np.all(w[:, 0] == 1) and np.array_equal(w[:, 1], counts)
    assert np.array_equal(w[:, 2], counts * two[:, 1])
    assert w[w[:, 1] == 0, 2].sum() == 0
    assert np.any((counts > 0) & (two[:, 1] > 1))     # the product is not just the counts


def test_checkpoint_flow_counts_the_particles_per_cell(tmp_path):
    """checkpoint_flow: the nodal velocity and a bincount of the particles' mesh cells, read in
    blocks; a file of another mesh (a cell beyond it, a node count that differs) gives nothing."""
    import h5py
    from pfem2mpi.mesh import checkpoint_flow
    path = tmp_path / "c.h5"
    V = np.arange(12.0).reshape(6, 2)
    with h5py.File(path, "w") as f:
        f["nodes/velocity"] = V
        f["particles/cell"] = np.array([0, 3, 3, 1, 3, 0, 4])
    v, counts = checkpoint_flow(path, 6, 5, chunk=3)
    assert np.array_equal(v, V) and counts.tolist() == [2, 1, 0, 3, 1]
    assert checkpoint_flow(path, 6, 4) == (None, None)       # cell 4 is not in a 4-cell mesh
    assert checkpoint_flow(path, 7, 5) == (None, None)
    assert checkpoint_flow(tmp_path / "missing.h5", 6, 5) == (None, None)


GEO = """Point(1) = {0,0,0,SIZE}; Point(2) = {1,0,0,SIZE}; Point(3) = {1,1,0,SIZE};
Point(4) = {0,1,0,SIZE}; Line(1) = {1,2}; Line(2) = {2,3}; Line(3) = {3,4}; Line(4) = {4,1};
Curve Loop(1) = {1,2,3,4}; Plane Surface(1) = {1};
Physical Curve("walls") = {1,2,3,4}; Physical Surface("fluid") = {1};
"""


@pytest.mark.parametrize("extra, size, cells", [
    ("Transfinite Curve{1,2,3,4} = 41; Transfinite Surface{1};\n", 1.0, 3200),  # 40 x 40 x 2
    ("Mesh 2;\n", 0.02, None),                 # meshed by the file itself
    ("", 0.02, None)])
def test_geo_files_are_counted_right_before_meshing(tmp_path, extra, size, cells):
    """A .geo mesh is estimated before it is made (mesh.max_cells); transfinite and self-meshed
    files, whose count does not follow gmsh's size factor, are not refused."""
    path = tmp_path / "m.geo"
    path.write_text(GEO.replace("SIZE", str(size)) + extra)
    gm = read_gmsh(str(path), 1.0, 5_000_000, allow_geo=True)
    if cells is not None:
        assert len(gm.cells) == cells
    else:
        assert 4000 < len(gm.cells) < 8000        # about 2 / (0.433 * 0.02^2) = 5,800
    with pytest.raises(RunError, match="more than mesh.max_cells = 100"):
        read_gmsh(str(path), 1.0, 100, allow_geo=True)


@pytest.mark.timeout(120)     # a hang guard: meshing 2e10 triangles would take days
def test_a_geo_file_with_a_size_typo_is_refused_before_meshing(tmp_path):
    path = tmp_path / "m.geo"
    path.write_text(GEO.replace("SIZE", "1e-5"))
    with pytest.raises(RunError, match=r"would have about 2\.\d+e\+10 triangles"):
        read_gmsh(str(path), 1.0, 5_000_000, allow_geo=True)   # (about 0.3 s: the estimate)


def test_no_mesh_file_runs_gmsh_script(tmp_path):
    """gmsh runs .geo commands (SystemCall: shell commands), parses a file of an unknown kind as
    .geo and merges a FILE.opt beside the file it opens: none of these may run unless the
    command line allows .geo files, and a .msh is read through a private link (no .opt)."""
    from pfem2mpi import geometry
    marker = tmp_path / "RAN"
    script = f'SystemCall "touch {marker}";\n'
    good = tmp_path / "good.msh"
    geometry.generate("cavity", {"size": 0.25, "wall_size": 0.25}, str(good))
    (tmp_path / "good.msh.opt").write_text(script)       # merged by gmsh.open("good.msh")
    gm = read_gmsh(str(good))
    assert len(gm.cells) > 0 and not marker.exists()
    (tmp_path / "evil.geo").write_text(script)
    with pytest.raises(RunError, match=r"is a gmsh script \(\.geo\), which can run shell commands"):
        read_gmsh(str(tmp_path / "evil.geo"))
    (tmp_path / "evil.txt").write_text(script)
    (tmp_path / "evil2.msh").write_text(script)
    for name in ("evil.txt", "evil2.msh"):
        with pytest.raises(RunError, match=r"is not a gmsh \.msh file .* the first line is b'SystemCall"):
            read_gmsh(str(tmp_path / name))
    assert not marker.exists()


def test_other_elements_are_named(tmp_path):
    """A quadrilateral mesh is refused with the element's name, not only gmsh's type number."""
    import gmsh
    path = str(tmp_path / "quads.msh")
    gmsh.initialize(readConfigFiles=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.occ.addRectangle(0, 0, 0, 1, 1)
        gmsh.model.occ.synchronize()
        gmsh.model.addPhysicalGroup(2, [1], 1)
        gmsh.model.setPhysicalName(2, 1, "fluid")
        gmsh.model.addPhysicalGroup(1, [1, 2, 3, 4], 2)
        gmsh.model.setPhysicalName(1, 2, "walls")
        gmsh.option.setNumber("Mesh.RecombineAll", 1)
        gmsh.option.setNumber("Mesh.MeshSizeMax", 0.5)
        gmsh.model.mesh.generate(2)
        gmsh.write(path)
    finally:
        gmsh.finalize()
    with pytest.raises(RunError, match=r"only 3-node triangles are supported, found Quadrilateral 4 "
                                       r"elements \(gmsh element type 3\)"):
        read_gmsh(path)
