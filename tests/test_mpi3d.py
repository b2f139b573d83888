"""3D through the same solver: DFG 3D-1Z on a coarse tetrahedral mesh, 10 steps.

- 1, 2 and 3 ranks (3 oversubscribed) give the same forces (fx, fy, fz), pressure probes and
  fields to round-off (1e-10 relative; measured ~1e-14), and the same particle balance;
- a restart 2 -> 1 and 1 -> 2 continues the uninterrupted run (same particles bitwise, forces
  to 1e-10);
- at a large step (max CFL about 38) on 3 ranks particles cross more than one rank in a step
  and all arrive (the balance is exact, migration takes more than two rounds);
- the XDMF output is a Tetrahedron mesh that meshio reads back;
- SIGTERM on one rank of a 3D run stops it after the step with a checkpoint that restarts;
  so does --max-wall-time.
"""
import json
import os

import h5py
import numpy as np
import pytest

from pfem2mpi.io import read_fields, read_forces

from conftest import ROOT, mpirun

CASE = os.path.join(ROOT, "cases", "dfg_3d1z.toml")
COARSE = ["--set", "mesh.params={size = 0.1, cylinder_size = 0.04, wake_size = 0.06}",
          "--set", "time.dt=0.05", "--quiet"]
N = 5


def run(n, out, *args, env=None, rc=0):
    r = mpirun(n, [CASE, "--out", str(out)] + COARSE + list(args), timeout=600, env=env)
    assert r.returncode == rc, r.stderr[-3000:]
    return out


def ckpt(out, step):
    return os.path.join(out, "checkpoints", f"ckpt_{step:08d}.h5")


def load(d):
    f = read_forces(os.path.join(d, "forces_cylinder.csv"))
    p = np.loadtxt(os.path.join(d, "pressure.csv"), delimiter=",", skiprows=1)
    return ({k: np.array(v) for k, v in f.items()}, p, read_fields(d),
            json.loads(open(os.path.join(d, "summary.json")).read()))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("mpi3d")
    os.environ.setdefault("PFEM2MPI_CACHE", str(base / "cache"))
    out = {n: run(n, base / f"n{n}", "--steps", str(2 * N), "--set", f"checkpoint.every={N}",
                  "--set", "checkpoint.keep=5", "--set", "output.every=5") for n in (1, 2, 3)}
    return base, out


@pytest.mark.mpi
@pytest.mark.parametrize("n", [2, 3])
def test_3d_forces_probes_and_fields_agree_across_rank_counts(runs, n):
    _, out = runs
    fa, pa, Fa, sa = load(out[1])
    fb, pb, Fb, sb = load(out[n])
    assert len(fa["fx"]) == 2 * N and sa["cells"] > 3000 and Fa["points"].shape[1] == 3
    for k in ("fx", "fy", "fz", "cd", "cl", "cz"):
        assert np.abs(fa[k] - fb[k]).max() <= 1e-10 * np.abs(fa[k]).max(), k
    assert np.abs(fa["fx"]).min() > 0
    assert np.abs(pa - pb).max() <= 1e-10 * np.abs(pa).max()
    for k in ("velocity", "pressure"):
        assert np.abs(Fa[k] - Fb[k]).max() <= 1e-10 * np.abs(Fa[k]).max(), k
    assert sa["particle_balance"] == sb["particle_balance"]
    assert sa["particle_balance"]["seeded"] - sa["particle_balance"]["outflow"] \
        - sa["particle_balance"]["deleted"] == sa["particle_balance"]["alive"]
    assert sb["migration"]["sent"] > 0


def test_3d_summary_reports_the_constant_solvers(runs):
    _, out = runs
    s = load(out[2])[3]
    # the coarse mesh's pressure (about 1.5k rows) is below fem.DIRECT_MAX_ROWS: one Cholesky
    # application per solve; the viscous system is CG + Jacobi in 3D
    assert s["solver_iterations"]["p_"] == 1.0
    assert 3 <= s["solver_iterations"]["vel_"] <= 100
    assert [len(v) for v in s["solver_memory_mb"].values()] == [2, 2]
    assert s["solver_setup_seconds"] > 0
    # memory: the particle buffers hold at least 73 bytes a particle (3D FIELDS) and at most
    # the slack of their growth (1.25 n + 64, Particles.append) and of the particles that left
    # since; the ranks' peaks lie above their start-up sizes
    m = s["memory"]
    held = sum(m["held_mb"]["particles"]) * 2 ** 20
    assert 73 * s["particles"] <= held <= 1.6 * 73 * s["particles"]
    assert all(k > 0 for k in m["kb_per_owned_node"]) and len(m["start_rss_mb"]) == 2


@pytest.mark.mpi
def test_3d_pressure_by_cg_gamg_agrees_across_rank_counts(runs, tmp_path):
    """Above fem.DIRECT_MAX_ROWS the 3D pressure goes to CG + GAMG (rtol 1e-10): its aggregates
    depend on the partition, so 1 and 2 ranks agree to the solver tolerance, not to round-off."""
    _, out = runs
    gamg = ["--steps", "4", "--set", "solver.petsc_options={p_ksp_type = \"cg\", p_pc_type = "
            "\"gamg\", p_ksp_rtol = 1e-10}"]
    f = {n: read_forces(os.path.join(run(n, tmp_path / f"g{n}", *gamg), "forces_cylinder.csv"))
         for n in (1, 2)}
    s = json.loads((tmp_path / "g2" / "summary.json").read_text())
    assert 5 <= s["solver_iterations"]["p_"] <= 60
    ref, _, _, _ = load(out[1])                   # the LU run
    for k in ("fx", "fy"):
        a, b = np.array(f[1][k]), np.array(f[2][k])
        scale = np.abs(ref[k][:4]).max()
        assert np.abs(a - b).max() <= 1e-7 * scale, k
        assert np.abs(a - ref[k][:4]).max() <= 1e-7 * scale, k


@pytest.mark.mpi
@pytest.mark.parametrize("src,dst", [(2, 1), (1, 2)])
def test_3d_restart_across_rank_counts(runs, src, dst):
    base, out = runs
    d0 = run(dst, base / f"load{src}to{dst}", "--restart", ckpt(out[src], N), "--steps", "0")
    with h5py.File(ckpt(out[src], N)) as a, h5py.File(ckpt(d0, N)) as b:
        assert a["particles/x"].shape[1] == 3 and a["particles/pid"].shape[0] > 10000
        for k in ("particles/pid", "particles/x", "particles/v", "nodes/velocity",
                  "nodes/pressure", "nodes/velocity_prev", "nodes/acceleration_prev"):
            assert np.array_equal(a[k][...], b[k][...]), k
    d = run(dst, base / f"cont{src}to{dst}", "--restart", ckpt(out[src], N), "--steps", str(N))
    fa, pa, _, _ = load(out[src])
    fb, pb, _, _ = load(d)
    assert np.array_equal(fb["step"], np.arange(1, 2 * N + 1))
    for k in ("fx", "fy", "fz"):
        assert np.abs(fa[k] - fb[k]).max() <= 1e-10 * np.abs(fa[k]).max(), k
    assert np.abs(pa - pb).max() <= 1e-10 * np.abs(pa).max()


@pytest.mark.mpi
def test_3d_particles_cross_several_ranks_in_one_step(tmp_path):
    # the channel flow everywhere from the start and dt 3: paths of up to 1.35 on a 2.5 long
    # channel cut in three, max CFL about 38
    d = run(3, tmp_path / "fast", "--steps", "2", "--set", "time.dt=3.0", "--set", "time.max_cfl=100",
            "--set", "initial.velocity=['16*0.45*y*z*(0.41-y)*(0.41-z)/0.41**4', '0', '0']")
    s = json.loads((d / "summary.json").read_text())
    b = s["particle_balance"]
    assert s["cfl_max"] > 20
    assert b["seeded"] - b["outflow"] - b["deleted"] == b["alive"]
    assert s["migration"]["rounds"] > 2 * 2            # one step needed a second hop (measured 6)
    assert s["migration"]["sent"] > 10000


def test_3d_xdmf_reads_with_meshio(runs):
    import meshio
    _, out = runs
    with meshio.xdmf.TimeSeriesReader(os.path.join(out[2], "fields.xdmf")) as r:
        points, cells = r.read_points_cells()
        assert points.shape[1] == 3 and cells[0].type == "tetra"
        t, pd, _ = r.read_data(r.num_steps - 1)
    F = read_fields(out[2])
    assert np.array_equal(cells[0].data, F["cells"])
    assert pd["velocity"].shape == (len(points), 3) and pd["vorticity"].shape == (len(points), 3)
    assert np.allclose(pd["velocity"], F["velocity"])


@pytest.mark.mpi
def test_3d_sigterm_writes_a_checkpoint_that_restarts(runs, tmp_path):
    _, out = runs
    d = run(2, tmp_path / "term", "--steps", "50", env={"PFEM2MPI_TEST_HOOK": "signal:3:1"},
            rc=128 + 15)
    s = json.loads((d / "summary.json").read_text())
    assert s["stopped"] == "signal SIGTERM" and s["steps"] == 3
    run(2, d, "--restart", "latest", "--steps", "2")
    fa, _, _, _ = load(out[2])
    fb, _, _, _ = load(d)
    assert np.array_equal(fb["step"], np.arange(1, 6))
    assert np.abs(fa["fx"][:5] - fb["fx"]).max() <= 1e-10 * np.abs(fa["fx"]).max()


@pytest.mark.mpi
def test_3d_max_wall_time_writes_a_checkpoint_that_restarts(runs, tmp_path):
    _, out = runs
    d = run(2, tmp_path / "wall", "--steps", "50", "--max-wall-time", "00:00:01")
    s = json.loads((d / "summary.json").read_text())
    # the budget is gone after the first step (mesh load and warm-up count), so it stops there
    assert s["stopped"].startswith("--max-wall-time") and s["steps"] == 1
    assert os.path.exists(ckpt(d, 1))
    run(2, d, "--restart", "latest", "--steps", "3")
    fa, _, _, _ = load(out[2])
    fb, _, _, _ = load(d)
    assert np.array_equal(fb["step"], np.arange(1, 5))
    assert np.abs(fa["fx"][:4] - fb["fx"]).max() <= 1e-10 * np.abs(fa["fx"]).max()


def test_check_describes_a_3d_case(tmp_path):
    r = mpirun(1, ["check", CASE, "--ranks", "3"] + COARSE[:2], timeout=300,
               env={"PFEM2MPI_CACHE": str(tmp_path / "cache")})
    assert r.returncode == 0, r.stderr[-2000:]
    out = r.stdout
    cells = int(__import__("re").search(r"(\d+) tetrahedra, cell size h = \(6 volume\)\^\(1/3\)", out).group(1))
    assert cells > 3000
    assert f"particles: {4 * cells * 2} at the start" in out
    assert "cylinder" in out and " faces " in out and "cut faces" in out
    assert "partition for 3 ranks" in out
