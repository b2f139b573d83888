"""The benchmark scripts in jobs/ still run (tiny sizes; their timings are not asserted)."""
import csv
import os
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT
from pfem2mpi import simplex


def scaling(*args):
    env = dict(os.environ, PYTHONPATH=ROOT, OMPI_MCA_rmaps_base_oversubscribe="1")
    r = subprocess.run([sys.executable, os.path.join(ROOT, "jobs", "scaling.py")] + list(args),
                       capture_output=True, text=True, timeout=600, env=env, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]


@pytest.mark.mpi
def test_strong_scaling_script_writes_its_table(tmp_path):
    out = tmp_path / "scaling"
    scaling("strong", os.path.join(ROOT, "cases", "dfg_2d1.toml"), "--ranks", "1", "2",
            "--steps", "3", "--set", "mesh.params.size=0.05", "--out", str(out))
    rows = list(csv.DictReader(open(out / "runs.csv")))
    assert [int(x["ranks"]) for x in rows] == [1, 2]
    assert rows[0]["cells"] == rows[1]["cells"]
    assert float(rows[0]["efficiency_s_per_step"]) == 1.0
    assert 0.0 < float(rows[1]["efficiency_s_per_step"]) < 2.0
    assert float(rows[1]["II_streamlines"]) > 0.0
    assert (out / "scaling.png").stat().st_size > 1000


@pytest.mark.mpi
def test_weak_scaling_grows_the_mesh(tmp_path):
    out = tmp_path / "weak"
    scaling("weak", os.path.join(ROOT, "cases", "cavity_re100.toml"), "--ranks", "1", "2",
            "--steps", "2", "--set", "mesh.params.size=0.08", "--set", "mesh.params.wall_size=0.08",
            "--scale", "mesh.params.size", "--scale", "mesh.params.wall_size", "--out", str(out))
    rows = list(csv.DictReader(open(out / "runs.csv")))
    ratio = int(rows[1]["cells"]) / int(rows[0]["cells"])
    assert 1.5 < ratio < 2.6          # about twice the cells on twice the ranks


@pytest.mark.mpi
def test_mesh_cost_grows_the_mesh_on_fixed_ranks(tmp_path):
    out = tmp_path / "mesh"
    scaling("mesh", os.path.join(ROOT, "cases", "cavity_re100.toml"), "--ranks", "2",
            "--factors", "1", "4", "--steps", "2", "--set", "mesh.params.size=0.08", "--set",
            "mesh.params.wall_size=0.08", "--scale", "mesh.params.size", "--scale",
            "mesh.params.wall_size", "--scale", "time.dt", "--out", str(out))
    rows = list(csv.DictReader(open(out / "runs.csv")))
    assert [float(r["factor"]) for r in rows] == [1.0, 4.0]
    assert 3.0 < int(rows[1]["nodes"]) / int(rows[0]["nodes"]) < 5.0     # about 4 times the nodes
    # the same CFL: dt scaled with h (measured 0.23 and 0.20 on these tiny meshes)
    assert abs(float(rows[1]["cfl_max"]) / float(rows[0]["cfl_max"]) - 1.0) < 0.3
    assert float(rows[1]["us_per_step_per_node"]) > 0.0


@pytest.mark.mpi
def test_dt_study_script_launches_its_runs(tmp_path):
    """The script imports pfem2mpi (an MPI singleton) and then starts mpirun: the child must get a
    clean environment, or it exits 1 silently."""
    env = dict(os.environ, PYTHONPATH=ROOT, OMPI_MCA_rmaps_base_oversubscribe="1",
               OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1")
    out = tmp_path / "dt"
    r = subprocess.run([sys.executable, os.path.join(ROOT, "jobs", "dt_study.py"), "--dts", "0.02",
                        "--end", "3.2", "--set", "mesh.params.size=0.05", "--set",
                        "mesh.params.cylinder_size=0.02", "--set", "mesh.params.wake_size=0.03",
                        "--out", str(out)], capture_output=True, text=True, timeout=600, env=env, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    table = (out / "table.md").read_text()
    assert "| 0.02 |" in table
    cfl = float(table.split("| 0.02 |")[1].split("|")[0])
    assert 0.0 < cfl < 40.0


@pytest.mark.mpi
def test_soak_script_counts_runs_and_killed_runs(tmp_path):
    """jobs/soak.py with its wrappers (direct per-rank stderr, phase log) and a SIGKILLed run: the
    count line says every counted run passed (a failure here is a start-up bug, never retried)."""
    env = dict(os.environ, PYTHONPATH=ROOT, OMPI_ALLOW_RUN_AS_ROOT="1",
               OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1", PFEM2MPI_CACHE=str(tmp_path / "cache"))
    r = subprocess.run([sys.executable, os.path.join(ROOT, "jobs", "soak.py"), "--runs", "3",
                        "--ranks", "1", "2", "--kill-every", "2", "--kill-after", "0.5", "1.0",
                        "--direct-stderr", "--phase-log", "--seed", "1",
                        "--keep", str(tmp_path / "keep")],
                       capture_output=True, text=True, timeout=600, env=env, cwd=ROOT)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    last = r.stdout.strip().splitlines()[-1]
    assert last.startswith("soak: 0 failures of 3 runs (") and "killed runs" in last, last


def read_polymesh(pm):
    """points, faces (lists of node ids), owner, neighbour of an ascii polyMesh."""
    def body(name):
        text = (pm / name).read_text()
        text = text[text.index("\n", text.index("}")) + 1:]
        n = int(text.split()[0])
        return n, text[text.index("(") + 1:text.rindex(")")]
    _, t = body("points")
    pts = np.array([[float(v) for v in r.split()] for r in t.replace("(", " ").split(")") if r.strip()])
    _, t = body("faces")
    faces = [[int(v) for v in r.split("(")[1].split()] for r in t.split(")") if "(" in r]
    own = np.array(body("owner")[1].split(), dtype=int)
    nei = np.array(body("neighbour")[1].split(), dtype=int)
    return pts, faces, own, nei


def face_area_vector(x):
    """Area vector of a planar or nearly planar polygon (right-hand rule)."""
    c = x.mean(axis=0)
    return 0.5 * sum(np.cross(x[i] - c, x[(i + 1) % len(x)] - c) for i in range(len(x)))


@pytest.mark.parametrize("kind, params, dz", [("cavity", {"size": 0.1, "wall_size": 0.1}, 0.1),
                                              ("cavity3d", {"size": 0.25}, None)])
def test_icofoam_polymesh_is_closed_and_oriented(mesh_dir, tmp_path, monkeypatch, kind, params, dz):
    """jobs/icofoam_compare.py writes the OpenFOAM mesh itself (no OpenFOAM needed for that
    part): prisms from triangles, the tetrahedra themselves in 3D.  Every interior facet once,
    every named boundary facet once (2D: two triangles per cell more); interior faces ordered
    by owner then neighbour with owner < neighbour; and every cell closed, its faces' area
    vectors pointing out of it (owner) or into it (neighbour): they sum to zero per cell, and
    each points from the owner's centre towards the face."""
    monkeypatch.syspath_prepend(os.path.join(ROOT, "jobs"))
    import icofoam_compare
    from conftest import global_mesh
    gm = global_mesh(mesh_dir, kind, **params)
    d, Nc = gm.dim, len(gm.cells)
    patches = icofoam_compare.polymesh(gm, dz, str(tmp_path))
    facets = {tuple(sorted(f)) for c in gm.cells for f in c[simplex.FACES[d]]}
    n_interior = len(facets) - len(gm.bedges)
    sizes = {name: nf for name, _, nf, _ in patches}
    assert sum(v for k, v in sizes.items() if k != "frontAndBack") == len(gm.bedges)
    assert sizes.get("frontAndBack", 0) == (2 * Nc if d == 2 else 0)
    assert patches[0][1] == n_interior                      # boundary faces start after them
    pts, faces, own, nei = read_polymesh(tmp_path / "constant" / "polyMesh")
    assert len(faces) == len(own) == n_interior + len(gm.bedges) + (2 * Nc if d == 2 else 0)
    assert len(nei) == n_interior and (own[:n_interior] < nei).all()
    assert (np.diff(own[:n_interior] * Nc + nei) > 0).all()
    S = np.array([face_area_vector(pts[f]) for f in faces])
    fc = np.array([pts[f].mean(axis=0) for f in faces])
    corners = gm.cells if d == 3 else np.hstack([gm.cells, gm.cells + len(gm.points)])
    centre = pts[corners].mean(axis=1)
    closure = np.zeros((Nc, 3))
    np.add.at(closure, own, S)
    np.add.at(closure, nei, -S[:n_interior])
    scale = np.abs(S).max()
    assert np.abs(closure).max() < 1e-12 * scale
    assert (np.einsum("fa,fa->f", S, fc - centre[own]) > 0).all()
    # the boundary faces' area vectors the flux balance uses are the polyMesh faces' own
    for name, start, nf, fac in patches:
        if fac is not None:
            got = icofoam_compare.face_vectors(gm, fac, dz)
            assert np.abs(got - S[start:start + nf]).max() < 1e-12 * scale, name


def test_icofoam_boundary_flux_balance_by_hand(monkeypatch):
    """velocity_values(balance=True): the net flux through the boundary (3 out, 2 in: 1 over an
    area of 4 that carries flow) is taken off along the normals of the faces that carry flow
    (0.25 each), a wall keeps its zero; without balance the values are as given."""
    monkeypatch.syspath_prepend(os.path.join(ROOT, "jobs"))
    import icofoam_compare
    patches = [("out", [1.0, 0.0, 0.0], np.zeros((2, 3)), np.array([[1.0, 0, 0], [2.0, 0, 0]])),
               ("in", [2.0, 0.0, 0.0], np.zeros((1, 3)), np.array([[-1.0, 0, 0]])),
               ("wall", [0.0, 0.0, 0.0], np.zeros((1, 3)), np.array([[0.0, 3.0, 0]]))]
    out, inl, wall = icofoam_compare.velocity_values(patches, 0.0, balance=True)
    assert np.allclose(out, [[0.75, 0, 0], [0.75, 0, 0]]) and np.allclose(inl, [[2.25, 0, 0]])
    assert not wall.any()
    flux = sum(float((v * S).sum()) for v, (_, _, _, S) in zip((out, inl, wall), patches))
    assert abs(flux) < 1e-15
    raw = icofoam_compare.velocity_values(patches, 0.0, balance=False)
    assert np.array_equal(raw[0], [[1.0, 0, 0], [1.0, 0, 0]])


@pytest.mark.mpi
def test_solver_benchmark_script_writes_its_table(tmp_path):
    """jobs/bench_solvers.py on a tiny 2D mesh, two choices of the pressure solver, 2 steps."""
    env = dict(os.environ, PYTHONPATH=ROOT, OMPI_MCA_rmaps_base_oversubscribe="1")
    r = subprocess.run([sys.executable, os.path.join(ROOT, "jobs", "bench_solvers.py"),
                        os.path.join(ROOT, "cases", "dfg_2d1.toml"), "--meshes", "size=0.06",
                        "--choices", "direct", "cg_gamg", "--steps", "2", "--ranks", "1",
                        "--out", str(tmp_path)], capture_output=True, text=True, timeout=600,
                       env=env, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    rows = [l.split("|")[1:-1] for l in (tmp_path / "dfg_2d1_p_.md").read_text().splitlines()
            if l.startswith("| size=")]
    assert [c[3].strip() for c in rows] == ["direct", "cg_gamg"]
    iterations = [float(c[6]) for c in rows]
    assert iterations[0] == 1.0 and iterations[1] > 1.0       # one Cholesky application; CG iterates
    assert rows[0][1] == rows[1][1] and int(rows[0][1]) > 100  # the same mesh, its cell count


def test_icofoam_settling_time_by_hand(monkeypatch):
    """compare's `settled`: the first time after which a history stays within tol of its mean
    over t >= t_from (hand-computed: the mean over t >= 3 is 1.0; the last sample more than
    0.5% off is at t = 1, so the history has settled from t = 2)."""
    monkeypatch.syspath_prepend(os.path.join(ROOT, "jobs"))
    import icofoam_compare
    t = [0.0, 1.0, 2.0, 3.0, 4.0]
    assert icofoam_compare.settled(t, [3.0, 2.0, 1.004, 1.0, 1.0], 3.0, 0.005) == 2.0
    assert icofoam_compare.settled(t, [1.0, 1.0, 1.0, 1.0, 1.0], 3.0, 0.005) == 0.0
    # still moving at the end: settled at the last sample
    assert icofoam_compare.settled(t, [1.0, 1.0, 1.0, 0.9, 1.1], 3.0, 0.005) == 4.0


@pytest.mark.mpi
def test_stage_memory_script_prints_every_stage(tmp_path):
    """jobs/stage_memory.py on 2 ranks, a tiny DFG 2D-1 mesh, 2 steps: a row per stage, the
    set-up and the checkpoint's write, each rank's peak above its rise (the numbers themselves
    are measurements)."""
    env = dict(os.environ, PYTHONPATH=ROOT, OMPI_ALLOW_RUN_AS_ROOT="1",
               OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1", OMPI_MCA_rmaps_base_oversubscribe="1")
    r = subprocess.run(["mpirun", "-n", "2", "--oversubscribe", sys.executable,
                        os.path.join(ROOT, "jobs", "stage_memory.py"),
                        os.path.join(ROOT, "cases", "dfg_2d1.toml"), "--steps", "2",
                        "--set", "mesh.params.size=0.06"], capture_output=True, text=True,
                       timeout=600, env=env, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    rows = {l[:24].strip(): l[24:].split() for l in r.stdout.splitlines()[1:] if l.strip()}
    assert set(rows) == {"set-up (operators)", "acceleration", "streamlines", "projection",
                         "viscous", "pressure", "correction", "reseed", "sort", "checkpoint write"}
    for name, cols in rows.items():         # "rise / peak" for each of the two ranks
        rise = [float(cols[0]), float(cols[3])]
        peak = [float(cols[2]), float(cols[5])]
        assert all(0.0 <= a < b for a, b in zip(rise, peak)), (name, cols)
