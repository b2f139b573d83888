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
