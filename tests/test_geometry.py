"""Tests for pfem2mpi.geometry: coarse meshes of every kind, read back with gmsh."""

import math
import os

import gmsh
import numpy as np
import pytest

from pfem2mpi import geometry


def naca0012_area(n=2000):
    """Area of the NACA 0012 section (chord 1), from a fine polygon."""
    x = 0.5 * (1 - np.cos(np.linspace(0.0, np.pi, n)))
    yt = 0.6 * (0.2969 * np.sqrt(x) - 0.1260 * x - 0.3516 * x**2
                + 0.2843 * x**3 - 0.1036 * x**4)
    return 2 * np.trapz(yt, x)


# kind: (coarse params, boundary names, bounding-rectangle area, hole area)
CASES = {
    "dfg": ({"size": 0.05}, {"inlet", "outlet", "walls", "cylinder"},
            2.2 * 0.41, math.pi * 0.05**2),
    "cavity": ({"size": 0.1, "wall_size": 0.05}, {"lid", "walls"}, 1.0, 0.0),
    "cylinder_box": ({"size": 2.0, "cylinder_size": 0.1, "wake_size": 0.5},
                     {"inlet", "outlet", "sides", "cylinder"}, 20.0 * 10.0, math.pi * 0.5**2),
    "naca0012": ({"size": 2.0, "airfoil_size": 0.05, "wake_size": 0.3},
                 {"inlet", "outlet", "sides", "airfoil"}, 15.0 * 10.0, naca0012_area()),
}


def read_mesh(path):
    """Physical names per dim, triangles (node indices), node coordinates and
    the 1D boundary edges of each named group, read with the gmsh API."""
    gmsh.initialize(readConfigFiles=False)
    gmsh.option.setNumber("General.Terminal", 0)
    try:
        gmsh.open(str(path))
        tags, xyz, _ = gmsh.model.mesh.getNodes()
        index = {int(t): i for i, t in enumerate(tags)}
        names = {1: set(), 2: set()}
        edges = {}  # boundary name -> list of sorted node-index pairs
        triangles = []
        for dim, ptag in gmsh.model.getPhysicalGroups():
            name = gmsh.model.getPhysicalName(dim, ptag)
            names[dim].add(name)
            for entity in gmsh.model.getEntitiesForPhysicalGroup(dim, ptag):
                types, _, nodes = gmsh.model.mesh.getElements(dim, entity)
                if dim == 2:
                    assert list(types) == [2], f"non-triangle elements {types}"
                    triangles.extend(np.asarray(nodes[0]).reshape(-1, 3).tolist())
                else:
                    assert list(types) == [1], f"non-line elements {types}"
                    for a, b in np.asarray(nodes[0]).reshape(-1, 2):
                        edges.setdefault(name, []).append(tuple(sorted((index[a], index[b]))))
        # every 2D element of the mesh must be a triangle, in or out of a group
        assert set(gmsh.model.mesh.getElements(2)[0]) == {2}
    finally:
        gmsh.finalize()
    tri = np.vectorize(index.get)(np.array(triangles, dtype=np.int64))
    return names, tri, xyz.reshape(-1, 3)[:, :2], edges


def triangle_areas(tri, xy):
    a, b, c = xy[tri[:, 0]], xy[tri[:, 1]], xy[tri[:, 2]]
    return 0.5 * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1])
                  - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))


@pytest.mark.parametrize("kind", sorted(CASES))
def test_mesh(kind, tmp_path):
    params, boundary_names, rect_area, hole_area = CASES[kind]
    path = tmp_path / f"{kind}.msh"
    geometry.generate(kind, params, str(path))
    assert os.listdir(tmp_path) == [path.name]  # no temporary file left behind
    assert path.read_text().startswith("$MeshFormat\n4.1 0 8\n")

    names, tri, xy, edges = read_mesh(path)
    assert names[1] == boundary_names
    assert names[2] == {"fluid"}

    # fluid area: the rectangle minus the hole (which is a polygon in the mesh)
    areas = triangle_areas(tri, xy)
    area = abs(areas.sum())
    assert area == pytest.approx(rect_area - hole_area, rel=5e-3)
    assert np.all(np.sign(areas) == np.sign(areas[0]))  # no inverted triangles
    if hole_area > 0:
        assert rect_area - area == pytest.approx(hole_area, rel=0.03)

    # the boundary edges of the triangulation are exactly the named 1D
    # elements, each in one group
    all_edges = [e for group in edges.values() for e in group]
    assert len(all_edges) == len(set(all_edges))
    tri_edges = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
    unique, count = np.unique(tri_edges, axis=0, return_counts=True)
    assert set(map(tuple, unique[count == 1].tolist())) == set(all_edges)


@pytest.mark.parametrize("kind", sorted(CASES))
def test_deterministic(kind, tmp_path):
    params = CASES[kind][0]
    first, second = tmp_path / "a.msh", tmp_path / "b.msh"
    geometry.generate(kind, params, str(first))
    geometry.generate(kind, params, str(second))
    assert len(read_mesh(first)[2]) == len(read_mesh(second)[2])
    assert first.read_bytes() == second.read_bytes()


def test_cavity_lid_is_top_edge(tmp_path):
    path = tmp_path / "cavity.msh"
    geometry.generate("cavity", CASES["cavity"][0], str(path))
    _, _, xy, edges = read_mesh(path)
    lid = np.array(edges["lid"]).ravel()
    assert np.allclose(xy[lid, 1], 1.0)
    walls = np.array(edges["walls"])
    assert not np.any(np.isclose(xy[walls, 1], 1.0).all(axis=1))  # no wall edge on y=1


def test_naca_nose_up(tmp_path):
    path = tmp_path / "naca.msh"
    geometry.generate("naca0012", {**CASES["naca0012"][0], "alpha_deg": 10.0}, str(path))
    _, _, xy, edges = read_mesh(path)
    airfoil = xy[np.unique(np.array(edges["airfoil"]))]
    nose = airfoil[np.argmin(airfoil[:, 0])]
    tail = airfoil[np.argmax(airfoil[:, 0])]
    assert nose[1] > 0 > tail[1]   # rotated about (0.25, 0): nose up, tail down
    assert tail[1] == pytest.approx(-0.75 * math.sin(math.radians(10.0)), abs=1e-6)


def test_uses_existing_gmsh_session(tmp_path):
    """An already initialized gmsh is used, not finalized, and its models kept."""
    gmsh.initialize(readConfigFiles=False)
    gmsh.option.setNumber("General.Terminal", 0)
    try:
        gmsh.model.add("mine")
        geometry.generate("cavity", CASES["cavity"][0], str(tmp_path / "c.msh"))
        assert "mine" in gmsh.model.list()
        assert "cavity" not in gmsh.model.list()
    finally:
        gmsh.finalize()
    assert read_mesh(tmp_path / "c.msh")[0][1] == {"lid", "walls"}


def test_no_gmsh_call_before_the_first_initialize(tmp_path):
    """gmsh 4.8's API calls before the first initialize() may exit the process with status 1
    (Msg::Error reads an uninitialized General.AbortOnError): in a fresh process, generating and
    reading a mesh must not make one.  Every gmsh.model call before initialize() fails here."""
    import subprocess
    import sys
    script = f"""
import gmsh
calls, init = [], gmsh.initialize
def guard(name, fn):
    def f(*a, **k):
        if not calls:
            raise SystemExit(f"gmsh.{{name}} called before gmsh.initialize()")
        return fn(*a, **k)
    return f
for name in ("list", "add", "getCurrent"):
    setattr(gmsh.model, name, guard("model." + name, getattr(gmsh.model, name)))
def initialize(*a, **k):
    calls.append(1)
    return init(*a, **k)
gmsh.initialize = initialize
from pfem2mpi import geometry, mesh
geometry.generate("cavity", {{"size": 0.3}}, {str(tmp_path / "c.msh")!r})
mesh.read_gmsh({str(tmp_path / "c.msh")!r})
print("ok", len(calls))
"""
    env = dict(os.environ, PYTHONPATH=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env,
                       timeout=120)
    assert r.returncode == 0 and r.stdout.split() == ["ok", "2"], r.stdout + r.stderr


def test_unknown_kind():
    with pytest.raises(ValueError, match="no_such_kind") as err:
        geometry.generate("no_such_kind", {}, "unused.msh")
    for kind in geometry.GENERATORS:
        assert kind in str(err.value)


def test_unknown_param(tmp_path):
    with pytest.raises(ValueError, match="bogus_size") as err:
        geometry.generate("dfg", {"bogus_size": 1.0}, str(tmp_path / "x.msh"))
    for key in ("size", "cylinder_size", "wake_size"):
        assert key in str(err.value)
    assert not os.listdir(tmp_path)


def test_cylinder_box_extents(tmp_path):
    # a wider box: the fluid area is the new rectangle minus the cylinder, the inlet at x = -8
    path = tmp_path / "wide.msh"
    geometry.generate("cylinder_box", {"size": 2.0, "cylinder_size": 0.1, "wake_size": 0.5,
                                       "upstream": 8.0, "downstream": 20.0, "half_width": 9.0},
                      str(path))
    names, tri, xy, edges = read_mesh(path)
    area = abs(triangle_areas(tri, xy).sum())
    assert area == pytest.approx(28.0 * 18.0 - math.pi / 4, rel=5e-3)
    assert xy[:, 0].min() == pytest.approx(-8.0) and xy[:, 1].max() == pytest.approx(9.0)
    with pytest.raises(ValueError, match="half_width"):
        geometry.generate("cylinder_box", {"half_width": 1.0}, str(tmp_path / "x.msh"))


# --------------------------------------------------------------------------------- 3D kinds

DFG3D_VOLUME = 2.5 * 0.41 * 0.41 - math.pi * 0.05**2 * 0.41
# kind: (params, {boundary name: exact area}, exact volume); each mesh takes about 3-5 s and is
# big enough (91k, 108k tetrahedra) that the estimate before it is an extrapolation, not the mesh
CASES_3D = {
    "dfg3d": ({"size": 0.04},
              {"inlet": 0.41**2, "outlet": 0.41**2,
               "walls": 4 * 2.5 * 0.41 - 2 * math.pi * 0.05**2,
               "cylinder": math.pi * 0.1 * 0.41}, DFG3D_VOLUME),
    "cavity3d": ({"size": 0.035}, {"lid": 1.0, "walls": 5.0}, 1.0),
    # the Ethier-Steinman box of jobs/verify.py: six named faces of [-1, 1]^3
    "box": ({"size": 0.07, "x0": -1.0, "y0": -1.0, "z0": -1.0},
            {n: 4.0 for n in ("left", "right", "bottom", "top", "back", "front")}, 8.0),
}


def read_mesh_3d(path):
    """(physical names {dim: set}, element types {dim: set} over the whole mesh, tetrahedra
    (node indices), node coordinates (n, 3), {surface name: triangles (node indices)}, the
    minimum signed inverse condition number of the tetrahedra (gmsh's AnalyseMeshQuality: gmsh
    4.8 has no mesh.getElementQualities))."""
    gmsh.initialize(readConfigFiles=False)
    gmsh.option.setNumber("General.Terminal", 0)
    try:
        gmsh.open(str(path))
        tags, xyz, _ = gmsh.model.mesh.getNodes()
        index = np.full(int(tags.max()) + 1, -1, dtype=np.int64)
        index[tags.astype(np.int64)] = np.arange(len(tags))
        names = {d: set() for d in range(4)}
        faces = {}
        for dim, ptag in gmsh.model.getPhysicalGroups():
            name = gmsh.model.getPhysicalName(dim, ptag)
            names[dim].add(name)
            if dim == 2:
                tri = [np.asarray(gmsh.model.mesh.getElements(2, e)[2][0]).reshape(-1, 3)
                       for e in gmsh.model.getEntitiesForPhysicalGroup(dim, ptag)]
                faces[name] = index[np.concatenate(tri).astype(np.int64)]
        types = {d: set(gmsh.model.mesh.getElements(d)[0].tolist()) for d in range(4)}
        etypes, _, nodes = gmsh.model.mesh.getElements(3)
        tet = index[np.concatenate([n.reshape(-1, 4) for n in nodes]).astype(np.int64)]
        gmsh.plugin.setNumber("AnalyseMeshQuality", "ICNMeasure", 1)
        gmsh.plugin.setNumber("AnalyseMeshQuality", "CreateView", 1)
        gmsh.plugin.setNumber("AnalyseMeshQuality", "DimensionOfElements", 3)
        gmsh.plugin.run("AnalyseMeshQuality")
        view = gmsh.view.getTags()[-1]
        data = gmsh.view.getModelData(view, 0)[2]
        min_icn = min(d[0] for d in data)
    finally:
        gmsh.finalize()
    return names, types, tet, xyz.reshape(-1, 3), faces, min_icn


def tet_volumes(tet, xyz):
    p = xyz[tet]
    return np.linalg.det(p[:, 1:] - p[:, :1]) / 6.0


def triangle_areas_3d(tri, xyz):
    p = xyz[tri]
    return 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)


@pytest.fixture(scope="module")
def mesh_3d(tmp_path_factory):
    """kind -> (path, the cell estimate made before meshing, the read mesh); made once."""
    made = {}

    def make(kind):
        if kind not in made:
            out = tmp_path_factory.mktemp(kind)
            path = out / f"{kind}.msh"
            estimates, real = [], geometry.estimate_cells

            def spy(*args, **kwargs):
                estimates.append(real(*args, **kwargs))
                return estimates[-1]
            geometry.estimate_cells = spy
            try:
                geometry.generate(kind, CASES_3D[kind][0], str(path))
            finally:
                geometry.estimate_cells = real
            assert os.listdir(out) == [path.name]  # no temporary file left behind
            made[kind] = path, estimates, read_mesh_3d(path)
        return made[kind]
    return make


@pytest.mark.parametrize("kind", sorted(CASES_3D))
def test_mesh_3d(kind, mesh_3d):
    params, areas, volume = CASES_3D[kind]
    path, estimates, (names, types, tet, xyz, faces, min_icn) = mesh_3d(kind)
    assert path.read_text()[:30].startswith("$MeshFormat\n4.1 0 8\n")
    assert names == {0: set(), 1: set(), 2: set(areas), 3: {"fluid"}}
    # 4-node tetrahedra, 3-node boundary triangles, nothing else in the file
    assert types == {0: set(), 1: set(), 2: {2}, 3: {4}}

    # gmsh orients its tetrahedra positively: none inverted, none flat; the volume is exact up
    # to the faceting of the cylinder (measured: 1.0e-4 relative for dfg3d, 1e-16 for the cube)
    vol = tet_volumes(tet, xyz)
    assert vol.min() > 0
    assert vol.sum() == pytest.approx(volume, rel=5e-4)
    assert min_icn > 0.1            # measured: 0.389 (dfg3d), 0.385 (cavity3d)

    # the boundary faces of the tetrahedra are exactly the named triangles, each in one group
    named = np.sort(np.concatenate(list(faces.values())), axis=1)
    assert len(np.unique(named, axis=0)) == len(named)
    tet_faces = np.sort(tet[:, [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]]].reshape(-1, 3), axis=1)
    unique, count = np.unique(tet_faces, axis=0, return_counts=True)
    assert count.max() == 2
    assert set(map(tuple, unique[count == 1].tolist())) == set(map(tuple, named.tolist()))

    # named surface areas: exact for the planes, the cylinder's within its faceting (-0.3%)
    for name, area in areas.items():
        tol = 1e-2 if name == "cylinder" else 1e-4
        assert triangle_areas_3d(faces[name], xyz).sum() == pytest.approx(area, rel=tol), name

    # the estimate before meshing (extrapolated from a coarser mesh: measured +1.6% for dfg3d,
    # +0.8% for cavity3d) is within 10% of the real count
    (estimate, done), = estimates
    assert not done
    assert estimate == pytest.approx(len(tet), rel=0.1)


def test_dfg3d_cylinder(mesh_3d):
    _, _, (_, _, tet, xyz, faces, _) = mesh_3d("dfg3d")
    assert xyz.min(axis=0) == pytest.approx([0, 0, 0], abs=1e-12)
    assert xyz.max(axis=0) == pytest.approx([2.5, 0.41, 0.41], abs=1e-12)
    cyl = xyz[np.unique(faces["cylinder"])]
    r = np.hypot(cyl[:, 0] - 0.5, cyl[:, 1] - 0.2)
    assert r == pytest.approx(np.full(len(r), 0.05), abs=1e-9)     # nodes on the cylinder
    assert cyl[:, 2].min() == pytest.approx(0.0) and cyl[:, 2].max() == pytest.approx(0.41)
    # no fluid node inside the cylinder; inlet and outlet are the planes x = 0, x = 2.5
    assert np.hypot(xyz[:, 0] - 0.5, xyz[:, 1] - 0.2).min() > 0.05 - 1e-9
    assert np.all(xyz[faces["inlet"], 0] == 0.0) and np.allclose(xyz[faces["outlet"], 0], 2.5)
    walls = xyz[faces["walls"]]                 # (n, 3, 3): every wall triangle in one wall plane
    on = [np.isclose(walls[:, :, a], v).all(axis=1) for a in (1, 2) for v in (0.0, 0.41)]
    assert np.all(np.sum(on, axis=0) == 1)
    # refined at the cylinder and in the wake; h = the edge of the regular tetrahedron of the
    # same volume, measured: 0.018 at the cylinder (cylinder_size 0.016), 0.025 in the wake
    # (wake_size 0.02), 0.048 downstream (size 0.04)
    h = np.cbrt(6 * np.sqrt(2) * tet_volumes(tet, xyz))
    c = xyz[tet].mean(axis=1)
    near = np.hypot(c[:, 0] - 0.5, c[:, 1] - 0.2) < 0.06
    wake = (c[:, 0] > 0.7) & (c[:, 0] < 1.2) & (np.abs(c[:, 1] - 0.2) < 0.08)
    far = c[:, 0] > 2.0
    assert h[near].mean() == pytest.approx(0.04 / 2.5, rel=0.25)
    assert h[far].mean() == pytest.approx(0.04, rel=0.25)
    assert h[near].mean() < 0.8 * h[wake].mean() and h[wake].mean() < 0.6 * h[far].mean()


def test_cavity3d_lid_and_wall_refinement(tmp_path):
    path = tmp_path / "c.msh"
    geometry.generate("cavity3d", {"size": 0.1, "wall_size": 0.05}, str(path))
    names, types, tet, xyz, faces, _ = read_mesh_3d(path)
    assert np.allclose(xyz[faces["lid"], 1], 1.0)
    assert not np.any(np.isclose(xyz[faces["walls"], 1], 1.0).all(axis=1))  # no wall face on y=1
    assert triangle_areas_3d(faces["lid"], xyz).sum() == pytest.approx(1.0, rel=1e-12)
    # wall_size 0.05 at the faces, 0.1 from distance 0.2 inward (h measured: 0.058 within 0.03
    # of the faces, 0.124 beyond 0.25)
    h = np.cbrt(6 * np.sqrt(2) * tet_volumes(tet, xyz))
    c = xyz[tet].mean(axis=1)
    wall_distance = np.minimum(c, 1 - c).min(axis=1)
    assert h[wall_distance < 0.03].mean() < 0.6 * h[wall_distance > 0.25].mean()


@pytest.mark.parametrize("kind, params", [("dfg3d", {"size": 0.12}), ("cavity3d", {"size": 0.2})])
def test_deterministic_3d(kind, params, tmp_path):
    first, second = tmp_path / "a.msh", tmp_path / "b.msh"
    geometry.generate(kind, params, str(first))
    geometry.generate(kind, params, str(second))
    assert first.read_bytes() == second.read_bytes()


@pytest.mark.timeout(120)     # a hang guard: meshing 5e7 tetrahedra would take about an hour
@pytest.mark.parametrize("kind, params, about", [("dfg3d", {"size": 0.005}, r"4\.\d+e\+07"),
                                                 ("cavity3d", {"size": 0.005}, r"[23](\.\d+)?e\+07")])
def test_too_large_3d_is_refused_before_meshing(kind, params, about, tmp_path):
    # (about 2-4 s: the estimate from a mesh of 8,000-64,000 tetrahedra)
    with pytest.raises(geometry.TooLarge,
                       match=rf"mesh.generator = '{kind}'.*would have about {about} tetrahedra, "
                             r"more than mesh.max_cells = 1000000"):
        geometry.generate(kind, params, str(tmp_path / "x.msh"), max_cells=1_000_000)
    assert not os.listdir(tmp_path)


@pytest.mark.parametrize("kind, keys", [("dfg3d", ("size", "cylinder_size", "wake_size")),
                                        ("cavity3d", ("size", "wall_size"))])
def test_unknown_param_3d(kind, keys, tmp_path):
    with pytest.raises(ValueError, match="bogus") as err:
        geometry.generate(kind, {"bogus": 1.0}, str(tmp_path / "x.msh"))
    for key in keys:
        assert key in str(err.value)
    with pytest.raises(ValueError, match="'size' must be > 0"):
        geometry.generate(kind, {"size": 0.0}, str(tmp_path / "x.msh"))
    assert not os.listdir(tmp_path)


@pytest.mark.timeout(120)     # a hang guard: meshing 1e9 tetrahedra would take days
@pytest.mark.parametrize("size", [0.1, 0.002])
def test_generate_mesh_takes_the_model_dimension(tmp_path, size):
    """generate_mesh(dim=None) meshes a 3D model (a .geo box) in 3D, and refuses it by its
    tetrahedra; with dim=2 it meshes the same model in 2D."""
    path = tmp_path / "box.geo"
    path.write_text('SetFactory("OpenCASCADE");\nBox(1) = {0, 0, 0, 1, 1, 1};\n'
                    f"Mesh.MeshSizeMin = {size}; Mesh.MeshSizeMax = {size};\n")
    gmsh.initialize(readConfigFiles=False)
    gmsh.option.setNumber("General.Terminal", 0)
    try:
        gmsh.open(str(path))
        if size == 0.1:
            geometry.generate_mesh(10_000_000, "box.geo")
            n = len(gmsh.model.mesh.getElements(3)[1][0])
            assert 4000 < n < 8000          # about 6 / 0.1^3
            gmsh.model.mesh.clear()
            geometry.generate_mesh(10_000_000, "box.geo", dim=2)
            assert len(gmsh.model.mesh.getElements(3)[0]) == 0
            assert len(gmsh.model.mesh.getElements(2)[0]) > 0
        else:                               # about 6 / 0.002^3 = 7.5e8
            with pytest.raises(geometry.TooLarge, match=r"about [5-9]\.\d+e\+08 tetrahedra"):
                geometry.generate_mesh(10_000_000, "box.geo")
    finally:
        gmsh.finalize()


def test_layer_heights_by_hand():
    # thicknesses 1, 1.5, 2.25, 1.5, 1 (ratio 1.5 from each end): sum 7.25
    assert geometry.layer_heights(5, 1.5) == pytest.approx(
        [1 / 7.25, 2.5 / 7.25, 4.75 / 7.25, 6.25 / 7.25, 1.0], rel=1e-14)
    assert geometry.layer_heights(4, 1.0) == pytest.approx([0.25, 0.5, 0.75, 1.0], rel=1e-14)


def test_dfg3d_extruded_in_layers(tmp_path, monkeypatch):
    """layers = 3: the (x, y) section meshed in 2D and extruded in z, graded toward z = 0 and
    z = 0.41: every node on one of the four planes, the same section on each, the boundary the
    named triangles, the volume exact to the cylinder's faceting."""
    path = tmp_path / "e.msh"
    estimates, real = [], geometry.estimate_cells

    def spy(*args, **kwargs):
        estimates.append(real(*args, **kwargs))
        return estimates[-1]
    monkeypatch.setattr(geometry, "estimate_cells", spy)
    geometry.generate("dfg3d", {"size": 0.02, "cylinder_size": 0.008, "layers": 3,
                                "layer_ratio": 1.5}, str(path))
    names, types, tet, xyz, faces, min_icn = read_mesh_3d(path)
    # the estimate before meshing, from a coarser section (the 2D rule: measured +2.6% here;
    # +4% for cases/dfg_3d1z_layers.toml, where the 3D fit had said +38%)
    (estimate, done), = estimates
    assert not done and estimate == pytest.approx(len(tet), rel=0.1)
    assert names[2] == {"inlet", "outlet", "walls", "cylinder"} and types[3] == {4}
    z = np.unique(np.round(xyz[:, 2], 12))
    assert z == pytest.approx(0.41 * np.array([0.0, 1 / 3.5, 2.5 / 3.5, 1.0]), abs=1e-12)
    section = [np.unique(np.round(xyz[np.isclose(xyz[:, 2], v)][:, :2], 9), axis=0) for v in z]
    assert len(section[0]) * 4 == len(xyz)
    assert all(np.array_equal(s, section[0]) for s in section)
    vol = tet_volumes(tet, xyz)
    assert vol.min() > 0 and vol.sum() == pytest.approx(DFG3D_VOLUME, rel=5e-3)
    named = np.sort(np.concatenate(list(faces.values())), axis=1)
    tet_faces = np.sort(tet[:, [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]]].reshape(-1, 3), axis=1)
    unique, count = np.unique(tet_faces, axis=0, return_counts=True)
    assert count.max() == 2
    assert set(map(tuple, unique[count == 1].tolist())) == set(map(tuple, named.tolist()))
    # the cylinder's nodes lie on it and only there; the walls include z = 0 and z = 0.41
    cyl = xyz[np.unique(faces["cylinder"])]
    assert np.hypot(cyl[:, 0] - 0.5, cyl[:, 1] - 0.2) == pytest.approx(np.full(len(cyl), 0.05), abs=1e-9)
    walls = xyz[faces["walls"]]
    bottom = np.isclose(walls[:, :, 2], 0.0).all(axis=1).sum()     # the section's triangles
    assert bottom > 1000 and bottom == np.isclose(xyz[unique[count == 1]][:, :, 2], 0.0).all(axis=1).sum()
    assert np.isclose(walls[:, :, 2], 0.41).all(axis=1).sum() == bottom
    with pytest.raises(ValueError, match=r"'layers' must be a whole number >= 0 .*got 2\.5"):
        geometry.generate("dfg3d", {"layers": 2.5}, str(tmp_path / "x.msh"))
    with pytest.raises(ValueError, match=r"'layer_ratio' must be a number >= 1, got 0\.5"):
        geometry.generate("dfg3d", {"layers": 3, "layer_ratio": 0.5}, str(tmp_path / "x.msh"))


def test_box_faces_are_named_by_their_planes(mesh_3d):
    """left / right at x = x0 / x1, bottom / top at y, back / front at z."""
    _, _, (_, _, _, xyz, faces, _) = mesh_3d("box")
    for name, axis, value in (("left", 0, -1), ("right", 0, 1), ("bottom", 1, -1), ("top", 1, 1),
                              ("back", 2, -1), ("front", 2, 1)):
        assert np.abs(xyz[faces[name], axis] - value).max() < 1e-12, name
