"""The same case on 1, 2 and 3 ranks (3 oversubscribed on a 2-core machine) agrees over 20 steps.

Tolerance: fields and forces agree to 1e-10 relative (measured: about 1e-15, the round-off of
parallel sums); the particle balance (seeded, outflow, deleted, alive) agrees exactly.
"""
import json
import os

import numpy as np
import pytest

from pfem2mpi.io import read_fields, read_forces

from conftest import ROOT, mpirun

COARSE = ["--set", "mesh.params.size=0.04", "--set", "mesh.params.cylinder_size=0.01",
          "--set", "mesh.params.wake_size=0.02", "--steps", "20", "--quiet"]
# dt 0.01: max CFL about 2 at 2D-2 (the default "blend" scheme); "trapezoidal" and "blend" at
# dt 0.02, max CFL about 4; "path" at dt 0.01
CASES = {"dfg_2d1": [], "dfg_2d2": ["--set", "time.dt=0.01"],
         "dfg_2d2 trapezoidal": ["--set", "time.dt=0.02", "--set", "solver.pressure_gradient='trapezoidal'"],
         "dfg_2d2 blend": ["--set", "time.dt=0.02"],
         "dfg_2d2 path": ["--set", "time.dt=0.01", "--set", "solver.pressure_gradient='path'"],
         "dfg_2d2 viscous on the mesh": ["--set", "time.dt=0.01", "--set", "solver.viscous='mesh'"]}
# the rank counts each case runs on: the scheme variants differ from the default only inside a
# rank's own cells, so 1 and 2 ranks show they are rank independent; 3 ranks (a rank with two
# neighbours, multi-hop migration at CFL 4) run for the two cases and the default scheme at dt 0.02
RANKS = {name: (1, 2) for name in CASES}
RANKS.update({"dfg_2d1": (1, 2, 3), "dfg_2d2": (1, 2, 3), "dfg_2d2 blend": (1, 2, 3)})


@pytest.fixture(scope="module", params=sorted(CASES))
def runs(request, tmp_path_factory):
    name = request.param
    base = tmp_path_factory.mktemp(name.replace(" ", "_"))
    env = {"PFEM2MPI_CACHE": str(base / "cache")}
    out = {}
    for n in RANKS[name]:
        d = base / f"n{n}"
        r = mpirun(n, [os.path.join(ROOT, "cases", f"{name.split()[0]}.toml"), "--out", str(d)]
                   + COARSE + CASES[name], env=env)
        assert r.returncode == 0, r.stderr[-3000:]
        out[n] = {"fields": read_fields(d),
                  "summary": json.loads((d / "summary.json").read_text()),
                  "forces": read_forces(d / "forces_cylinder.csv"),
                  "steps": np.loadtxt(d / "steps.csv", delimiter=",", skiprows=1)}
    return out


def parallel(runs):
    """The rank counts above 1 that the case ran on."""
    return [n for n in sorted(runs) if n > 1]


@pytest.mark.mpi
def test_fields_agree_across_rank_counts(runs):
    for n in parallel(runs):
        a, b = runs[1]["fields"], runs[n]["fields"]
        assert a["step"] == b["step"] == 20, n
        for k in ("velocity", "pressure"):
            scale = np.abs(a[k]).max()
            assert np.abs(a[k] - b[k]).max() <= 1e-10 * scale, (n, k)


@pytest.mark.mpi
def test_forces_agree_across_rank_counts(runs):
    for n in parallel(runs):
        a, b = runs[1]["forces"], runs[n]["forces"]
        assert len(a["cd"]) == len(b["cd"]) == 20, n
        for k in ("cd", "cl"):
            x, y = np.array(a[k]), np.array(b[k])
            assert np.abs(x - y).max() <= 1e-10 * np.abs(x).max(), (n, k)


@pytest.mark.mpi
def test_cfl_is_logged_every_step(runs):
    for n in parallel(runs):
        a, b = runs[1]["steps"], runs[n]["steps"]
        assert a.shape == b.shape == (20, 5), n
        assert np.array_equal(a[:, 0], np.arange(1, 21))
        assert (a[:, 2] > a[:, 3]).all() and a[:, 3].min() > 0          # max > mean > 0
        assert np.allclose(a[:, 2:4], b[:, 2:4], rtol=1e-10), n
        assert np.array_equal(a[:, 4], b[:, 4]), n                     # particles alive


@pytest.mark.mpi
def test_halo_counts_in_the_summary(runs):
    """summary.json "halo" (the README's communication model): owned cells and nodes add up
    to the mesh; one rank has no ghosts or neighbours and sends nothing; on 2 and 3 ranks every
    rank has a ghost layer and 1 .. n - 1 neighbours, the particles sent per step add up to the
    migration total over the 20 steps, 61 bytes each (2D), and the ghost exchanges per step do
    not depend on the rank count (the same stages run)."""
    from pfem2mpi.migration import wire
    for n in sorted(runs):
        s, h = runs[n]["summary"], runs[n]["summary"]["halo"]
        assert len(h["cells_owned"]) == n, n
        assert sum(h["cells_owned"]) == s["cells"] and sum(h["nodes_owned"]) == s["nodes"], n
        sent = np.array(h["particles_sent_per_step"])
        if n == 1:
            assert h["cells_ghost"] == [0] and h["nodes_ghost"] == [0] and h["neighbours"] == [0], n
            assert sent.tolist() == [0.0] and h["rounds_per_step"] == 1.0, n
        else:
            assert min(h["cells_ghost"]) > 0 and min(h["nodes_ghost"]) > 0, n
            assert 1 <= min(h["neighbours"]) and max(h["neighbours"]) <= n - 1, n
            assert abs(sent.sum() * 20 - s["migration"]["sent"]) < 1e-6 and sent.sum() > 0, n
            assert np.allclose(h["bytes_sent_per_step"], wire(2).itemsize * sent), n
            assert h["rounds_per_step"] > 1.0, n  # a round to send, one to see none left
        g1 = runs[1]["summary"]["halo"]["ghost_exchanges_per_step"]
        assert h["ghost_exchanges_per_step"] == g1 and g1["forward"] >= 5 and g1["reverse"] >= 1, n


@pytest.mark.mpi
def test_particle_balance_exact(runs):
    for n in sorted(runs):
        bal = runs[n]["summary"]["particle_balance"]
        assert bal["seeded"] - bal["outflow"] - bal["deleted"] == bal["alive"], n
        assert bal == runs[1]["summary"]["particle_balance"], n
        assert bal["outflow"] > 0, n
        if n > 1:   # particles really crossed between ranks
            assert runs[n]["summary"]["migration"]["sent"] > 0, n
            mig = runs[n]["summary"]["migration"]
            assert len(mig["wait_seconds"]) == len(mig["seconds"]) == n, n  # per rank (the estimate
            # itself: tests/test_particles.py, on a stub communicator)
        # the kernel's own rate: its seconds are a part of stage II's on every rank
        s = runs[n]["summary"]
        assert 0 < s["substeps_per_second_per_core_kernel"] < float("inf"), n
        if n == 1:
            assert s["substeps_per_second_per_core_kernel"] >= s["substeps_per_second_per_core"], n


DMPLEX_CHECK = """
import sys
import numpy as np
from mpi4py import MPI
from pfem2mpi.config import load_case
from pfem2mpi.mesh import dmplex_cells, load_mesh
case = load_case(sys.argv[1], ["mesh.params.size=0.04", "mesh.params.cylinder_size=0.01",
                               "mesh.params.wake_size=0.02"])
m = load_mesh(MPI.COMM_WORLD, case, keep_dmplex=True)
owned, overlap = dmplex_cells(m.dm, m.dm_cell)
ok = np.array_equal(owned, np.sort(m.cell_gid[:m.n_own_cells])) and \\
    np.array_equal(overlap, np.sort(m.cell_gid[m.n_own_cells:]))
total = MPI.COMM_WORLD.allreduce(len(owned))
print(f"rank {MPI.COMM_WORLD.rank} owned {len(owned)} overlap {len(overlap)} same {ok} total {total}")
"""


@pytest.mark.mpi
@pytest.mark.parametrize("n", [2, 3])
def test_dmplex_carries_the_metis_partition_and_overlap(tmp_path, n):
    """The METIS partition handed to a DMPlex through a shell partitioner and distributed with a
    one-cell overlap gives each rank exactly the solver's owned and ghost cells."""
    script = tmp_path / "check.py"
    script.write_text(DMPLEX_CHECK)
    r = mpirun(n, [os.path.join(ROOT, "cases", "dfg_2d1.toml")], timeout=300, script=script,
               env={"PFEM2MPI_CACHE": str(tmp_path / "cache")})
    assert r.returncode == 0, r.stderr[-3000:]
    import re
    found = re.findall(r"rank (\d+) owned (\d+) overlap (\d+) same (\w+) total (\d+)", r.stdout)
    assert sorted(int(f[0]) for f in found) == list(range(n))
    assert all(f[3] == "True" for f in found)
    assert sum(int(f[1]) for f in found) == int(found[0][4])
    assert min(int(f[2]) for f in found) > 0


@pytest.mark.mpi
@pytest.mark.parametrize("n", [1, 2])
def test_final_fields_in_hdf5_and_mesh_file_from_the_command_line(tmp_path, n):
    """`--set mesh.file=...` on a case with a generator runs on that file; the final fields are
    fields.h5's only output when output.every = 0 (written in blocks by every rank)."""
    from pfem2mpi import geometry
    from pfem2mpi.mesh import read_gmsh
    msh = tmp_path / "my.msh"
    geometry.generate("cavity", {"size": 0.1, "wall_size": 0.1}, str(msh))
    gm = read_gmsh(str(msh))
    d = tmp_path / "run"
    r = mpirun(n, [os.path.join(ROOT, "cases", "cavity_re100.toml"), "--out", str(d), "--set",
                   f"mesh.file='{msh}'", "--steps", "3", "--quiet"])
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads((d / "summary.json").read_text())
    assert s["cells"] == len(gm.cells) == 248 and s["nodes"] == len(gm.points)
    f = read_fields(d)
    assert f["step"] == 3 and abs(f["time"] - 0.06) < 1e-12        # dt 0.02
    assert np.array_equal(f["points"], gm.points) and np.array_equal(f["cells"], gm.cells)
    lid = np.isclose(f["points"][:, 1], 1.0) & (f["points"][:, 0] > 0) & (f["points"][:, 0] < 1)
    assert np.allclose(f["velocity"][lid], [1.0, 0.0])             # the lid's value
    import h5py
    with h5py.File(d / "fields.h5") as h:
        assert sorted(k for k in h if k.startswith("step_")) == ["step_00000003"]
    assert not (d / "fields.npz").exists()


@pytest.mark.mpi
def test_factorise_never_solves_both_systems_by_cg_and_agrees_with_the_factors(tmp_path):
    """solver.factorise = "never" (the least memory): in 2D the viscous system by CG + Jacobi on
    its upper 2 x 2 blocks (SBAIJ), the pressure by CG + GAMG, both to rtol 1e-10, on 1 and 2
    ranks; the forces of 10 steps agree with the factorised run's to the solvers' tolerance
    (GAMG's aggregates depend on the partition: not to round-off)."""
    case = os.path.join(ROOT, "cases", "dfg_2d2.toml")
    args = COARSE[:6] + ["--steps", "10", "--quiet", "--set", "time.dt=0.01"]
    env = {"PFEM2MPI_CACHE": str(tmp_path / "cache")}
    runs = {}
    for name, n, extra in (("direct", 1, []), ("never1", 1, ["--set", "solver.factorise='never'"]),
                           ("never2", 2, ["--set", "solver.factorise='never'"])):
        r = mpirun(n, [case, "--out", str(tmp_path / name)] + args + extra, env=env)
        assert r.returncode == 0, r.stderr[-3000:]
        runs[name] = (json.loads((tmp_path / name / "summary.json").read_text()),
                      read_forces(tmp_path / name / "forces_cylinder.csv"))
    s = runs["direct"][0]
    assert s["solvers"] == {"vel_": {"ksp": "preonly", "pc": "cholesky", "matrix": "seqaij"},
                            "p_": {"ksp": "preonly", "pc": "cholesky", "matrix": "seqaij"}}
    assert s["solver_iterations"] == {"vel_": 1.0, "p_": 1.0}
    for name, mat in (("never1", "seqsbaij"), ("never2", "mpisbaij")):
        s = runs[name][0]
        assert s["solvers"]["vel_"] == {"ksp": "cg", "pc": "jacobi", "matrix": mat}, name
        assert s["solvers"]["p_"]["ksp"] == "cg" and s["solvers"]["p_"]["pc"] == "gamg", name
        assert 3 <= s["solver_iterations"]["vel_"] <= 60 and 3 <= s["solver_iterations"]["p_"] <= 60
    # the viscous system's upper blocks: on one rank the stored matrices (with the pressure
    # system and its lift, both AIJ) take less than 0.6 of the factorised run's (0.48 measured
    # on the 260k-node mesh)
    held = [runs[k][0]["memory"]["held_mb"]["matrices"][0] for k in ("never1", "direct")]
    assert held[0] < 0.6 * held[1], held
    # the force's error relative to its size (the drag's, up to 21 at the impulsive start; c_L
    # is at most 0.05 in these steps): measured at most 1.1e-8 in c_D and 5.4e-9 in c_L
    ref = runs["direct"][1]
    scale = np.abs(ref["cd"]).max()
    for name in ("never1", "never2"):
        f = runs[name][1]
        for k in ("cd", "cl"):
            a, b = np.array(ref[k]), np.array(f[k])
            assert len(a) == len(b) == 10
            assert np.abs(a - b).max() <= 1e-8 * scale, (name, k)
    # a run short of memory goes on from a factorised run's checkpoint with factorise = never
    ck = tmp_path / "direct" / "checkpoints" / "ckpt_00000010.h5"
    r = mpirun(2, [case, "--out", str(tmp_path / "on"), "--restart", str(ck)] + COARSE[:6]
               + ["--quiet", "--set", "time.dt=0.01", "--steps", "2", "--set",
                  "solver.factorise='never'"], env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads((tmp_path / "on" / "summary.json").read_text())
    assert s["steps"] == 12 and s["solvers"]["vel_"]["matrix"] == "mpisbaij"
