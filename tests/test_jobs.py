"""The benchmark scripts in jobs/ still run (tiny sizes; their timings are not asserted)."""
import csv
import os
import subprocess
import sys

import pytest

from conftest import ROOT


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


def test_icofoam_polymesh_of_a_triangle_mesh(cavity_gm, tmp_path, monkeypatch):
    """jobs/icofoam_compare.py writes the prism mesh itself (no OpenFOAM needed for that part):
    every interior edge once, every named boundary edge once, two triangles per cell; each
    face's owner is a cell that holds its edge."""
    monkeypatch.syspath_prepend(os.path.join(ROOT, "jobs"))
    import icofoam_compare
    gm = cavity_gm
    patches = icofoam_compare.polymesh(gm, 0.1, str(tmp_path))
    Nc = len(gm.cells)
    edges = {tuple(sorted(e)) for c in gm.cells for e in ((c[0], c[1]), (c[1], c[2]), (c[2], c[0]))}
    n_interior = len(edges) - len(gm.bedges)
    sizes = {name: nf for name, _, nf, _, _ in patches}
    assert sizes["frontAndBack"] == 2 * Nc
    assert sum(v for k, v in sizes.items() if k != "frontAndBack") == len(gm.bedges)
    assert patches[0][1] == n_interior                      # boundary faces start after them
    pm = tmp_path / "constant" / "polyMesh"
    text = (pm / "faces").read_text()
    n_faces = int(text[text.index("\n", text.index("}")) + 1:].split()[0])
    assert n_faces == n_interior + len(gm.bedges) + 2 * Nc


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
    assert iterations[0] == 1.0 and iterations[1] > 1.0       # one LU application; CG iterates
    assert rows[0][1] == rows[1][1] and int(rows[0][1]) > 100  # the same mesh, its cell count
