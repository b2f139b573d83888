"""Checkpoints, restarts and the XDMF field series (DFG 2D-2 on a coarse mesh, dt 0.01).

Tolerances
- Same rank count: a restarted run continues the uninterrupted one bit for bit on 1 rank, and on
  2 ranks with checkpoint.rebalance = false (the fresh start's partition: two identical 2-rank
  runs are bitwise identical too).  With the default rebalance the restart partitions on the
  checkpoint's flow, so its sums run in another order: 1e-12 relative in forces and fields
  (measured 2.7e-15 in the lift, 5e-14 in the force coefficients).
- Across rank counts: the particle set after a restart is identical (ids, positions,
  velocities, bitwise) and forces over the next steps agree to 1e-10 relative (measured ~1e-15,
  the round-off of parallel sums, as in test_mpi).
"""
import json
import os
import shutil
import xml.etree.ElementTree as ET

import h5py
import numpy as np
import pytest

from pfem2mpi.io import read_fields, read_forces

from conftest import ROOT, local_meshes, mpirun

CASE = os.path.join(ROOT, "cases", "dfg_2d2.toml")
COARSE = ["--set", "mesh.params.size=0.04", "--set", "mesh.params.cylinder_size=0.01",
          "--set", "mesh.params.wake_size=0.02", "--set", "time.dt=0.01", "--quiet"]
N = 6      # restart after N of 2N steps


def run(n, out, *args, env=None, check=True):
    r = mpirun(n, [CASE, "--out", str(out)] + COARSE + list(args), env=env, timeout=300)
    if check:
        assert r.returncode == 0, r.stderr[-3000:]
    return r


def ckpt(out, step):
    return os.path.join(out, "checkpoints", f"ckpt_{step:08d}.h5")


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    d = tmp_path_factory.mktemp("ckpt")
    os.environ.setdefault("PFEM2MPI_CACHE", str(d / "cache"))
    return d


@pytest.fixture(scope="module")
def reference(base):
    """2N uninterrupted steps on 1 and 2 ranks, checkpoints every N, fields every 4 steps."""
    out = {}
    for n in (1, 2):
        d = base / f"ref{n}"
        run(n, d, "--steps", str(2 * N), "--set", f"checkpoint.every={N}", "--set",
            "checkpoint.keep=5", "--set", "output.every=4", "--set", "output.particles=true")
        out[n] = d
    return out


def forces(d):
    f = read_forces(os.path.join(d, "forces_cylinder.csv"))
    return {k: np.array(v) for k, v in f.items()}


def assert_close(a, b, rtol, exact=False):
    """Forces equal bit for bit, or to rtol of the force's magnitude (drag and lift together:
    the round-off of the surface sums is relative to their terms, and in these 12 steps from
    rest the lift is 1e-3 of the drag, so rtol of the lift alone would ask for less than one
    ulp of the sums; measured on 2 ranks: |d fy| 2.7e-15, 1e-12 of max |fy| 2.3e-15)."""
    for pair in (("fx", "fy"), ("cd", "cl")):
        scale = max(np.abs(a[k]).max() for k in pair)
        for k in pair:
            if exact:
                assert np.array_equal(a[k], b[k]), k
            else:
                assert np.abs(a[k] - b[k]).max() <= rtol * scale, k


@pytest.mark.mpi
@pytest.mark.parametrize("n, rebalance", [(1, True), (2, True), (2, False)])
def test_exact_continuation_same_rank_count(reference, base, n, rebalance):
    d = base / f"cont{n}_{rebalance}"
    run(n, d, "--restart", ckpt(reference[n], N), "--steps", str(N), "--set",
        f"checkpoint.every={N}", "--set", f"checkpoint.rebalance={str(rebalance).lower()}")
    a, b = forces(reference[n]), forces(d)
    # the CSV is continued: every step once, in order
    assert np.array_equal(b["step"], np.arange(1, 2 * N + 1))
    assert np.array_equal(a["time"], b["time"])
    exact = n == 1 or not rebalance
    assert_close(a, b, 1e-12, exact=exact)
    fa, fb = read_fields(reference[n]), read_fields(d)
    for k in ("velocity", "pressure"):
        err = np.abs(fa[k] - fb[k]).max() / np.abs(fa[k]).max()
        assert err <= (0.0 if exact else 1e-12), (k, err)
    sa = json.loads((reference[n] / "summary.json").read_text())
    sb = json.loads((d / "summary.json").read_text())
    # the partition: the fresh start's without rebalancing; with it, the checkpoint flow's
    # (on this case 2189 / 2206 cells against the fresh start's 2245 / 2150: deterministic)
    ha, hb = sa["halo"]["cells_owned"], sb["halo"]["cells_owned"]
    assert (ha == hb) == (n == 1 or not rebalance), (ha, hb)
    assert sa["load_balance"]["partition"] == "estimate"
    assert sb["load_balance"]["partition"] == ("estimate" if exact else "checkpoint")
    assert sa["particle_balance"] == sb["particle_balance"]
    assert sb["first_step"] == N and sb["steps"] == 2 * N


@pytest.mark.mpi
@pytest.mark.parametrize("src,dst", [(2, 1), (1, 2), (2, 3)])
def test_restart_across_rank_counts(reference, base, src, dst):
    # the state as the new partition holds it, written back at once: the same particles
    d0 = base / f"load{src}to{dst}"
    run(dst, d0, "--restart", ckpt(reference[src], N), "--steps", "0")
    with h5py.File(ckpt(reference[src], N)) as a, h5py.File(ckpt(d0, N)) as b:
        assert b.attrs["ranks"] == dst and a.attrs["ranks"] == src
        assert a["particles/pid"].shape[0] > 10000
        # the file's order: by cell, then id (the same for every rank count)
        cell, pid = a["particles/cell"][...], a["particles/pid"][...]
        assert np.array_equal(np.lexsort((pid, cell)), np.arange(len(pid)))
        for k in ("particles/pid", "particles/cell", "particles/x", "particles/v",
                  "nodes/velocity", "nodes/pressure", "nodes/velocity_prev",
                  "nodes/acceleration_prev"):
            assert np.array_equal(a[k][...], b[k][...]), k
        for k in ("seeded", "outflow", "deleted", "step", "time"):
            assert a.attrs[k] == b.attrs[k], k
    # and the next N steps agree with the source run's
    d = base / f"cont{src}to{dst}"
    run(dst, d, "--restart", ckpt(reference[src], N), "--steps", str(N))
    assert_close(forces(reference[src]), forces(d), 1e-10)


@pytest.mark.mpi
def test_sigkill_during_checkpoint_write_restarts_from_previous(reference, base):
    d = base / "killed"
    r = run(2, d, "--steps", str(2 * N), "--set", "checkpoint.every=4", check=False,
            env={"PFEM2MPI_TEST_HOOK": "kill_in_checkpoint:8:0"})
    assert r.returncode != 0
    assert os.path.exists(ckpt(d, 8) + ".tmp") and not os.path.exists(ckpt(d, 8))
    assert os.path.exists(ckpt(d, 4))
    assert len(forces(d)["step"]) == 8           # flushed every step up to the kill
    r = run(2, d, "--restart", "latest", "--steps", str(2 * N - 4), "--set", "checkpoint.every=4")
    f = forces(d)
    assert np.array_equal(f["step"], np.arange(1, 2 * N + 1))   # no duplicate, no gap
    assert_close(forces(reference[2]), f, 1e-10)
    assert sorted(os.listdir(d / "checkpoints")) == ["ckpt_00000008.h5", "ckpt_00000012.h5"]


@pytest.mark.mpi
@pytest.mark.parametrize("n", [1, 2])
def test_sigterm_writes_checkpoint_and_stops(base, n):
    d = base / f"sigterm{n}"
    r = run(n, d, "--steps", "50", check=False, env={"PFEM2MPI_TEST_HOOK": f"signal:3:{n - 1}"})
    assert r.returncode == 128 + 15, r.stderr[-2000:]
    s = json.loads((d / "summary.json").read_text())
    assert s["stopped"] == "signal SIGTERM" and s["steps"] == 3
    assert os.path.exists(ckpt(d, 3))
    assert len(forces(d)["step"]) == 3


@pytest.mark.mpi
def test_max_wall_time_stops_with_checkpoint(base):
    d = base / "walltime"
    run(2, d, "--steps", "500", "--max-wall-time", "00:00:01")
    s = json.loads((d / "summary.json").read_text())
    assert s["stopped"].startswith("--max-wall-time") and s["steps"] == 1
    assert os.path.exists(ckpt(d, 1))


@pytest.mark.mpi
def test_keeps_newest_k(base):
    d = base / "keep"
    run(1, d, "--steps", "7", "--set", "checkpoint.every=2", "--set", "checkpoint.keep=2")
    # every 2 steps, then one at the end (step 7): the newest two remain
    assert sorted(os.listdir(d / "checkpoints")) == ["ckpt_00000006.h5", "ckpt_00000007.h5"]


@pytest.mark.parametrize("n", [1, 2])
def test_xdmf_series_reads_with_meshio(reference, n):
    import meshio
    d = reference[n]
    fields = read_fields(d)
    with meshio.xdmf.TimeSeriesReader(str(d / "fields.xdmf")) as r:
        points, cells = r.read_points_cells()
        assert r.num_steps == 4                      # steps 0, 4, 8, 12
        assert np.array_equal(points, fields["points"])
        assert np.array_equal(cells[0].data, fields["cells"])
        times = []
        for k in range(r.num_steps):
            t, pd, _ = r.read_data(k)
            times.append(t)
        assert np.allclose(times, [0.0, 0.04, 0.08, 0.12])
        assert np.array_equal(pd["velocity"][:, :2], fields["velocity"])
        assert np.all(pd["velocity"][:, 2] == 0.0)
        assert np.array_equal(pd["pressure"], fields["pressure"])
        assert np.isfinite(pd["vorticity"]).all() and np.abs(pd["vorticity"]).max() > 10.0
    # the particles: a point cloud per output with the final count
    s = json.loads((d / "summary.json").read_text())
    grids = ET.parse(d / "particles.xdmf").getroot().findall(".//Grid[@GridType='Uniform']")
    assert len(grids) == 4
    assert int(grids[-1].find("Topology").get("NumberOfElements")) == s["particles"]
    with h5py.File(d / "particles.h5") as f:
        assert f["step_00000012/x"].shape == (s["particles"], 3)
        assert len(np.unique(f["step_00000012/id"][...])) == s["particles"]


@pytest.mark.mpi
def test_restart_continues_the_xdmf_series(reference, base):
    d = base / "xdmf_cont"
    shutil.copytree(reference[2], d)
    run(2, d, "--restart", ckpt(d, N), "--steps", str(N), "--set", "output.every=4",
        "--set", "output.particles=true")
    import meshio
    with meshio.xdmf.TimeSeriesReader(str(d / "fields.xdmf")) as r:
        r.read_points_cells()
        times = [r.read_data(k)[0] for k in range(r.num_steps)]
    assert np.allclose(times, [0.0, 0.04, 0.08, 0.12])      # 8 and 12 written again, once
    with h5py.File(d / "fields.h5") as f:
        assert sorted(k for k in f if k.startswith("step_")) == [
            f"step_{k:08d}" for k in (0, 4, 8, 12)]


# ----------------------------------------------------------------------------- bad checkpoints
def _snapshot(d):
    return {p: (os.path.getsize(os.path.join(d, p)), os.path.getmtime(os.path.join(d, p)))
            for p in os.listdir(d) if os.path.isfile(os.path.join(d, p))}


@pytest.fixture(scope="module")
def bad_files(reference, base):
    src = ckpt(reference[1], N)
    raw = open(src, "rb").read()
    files = {"truncated": base / "truncated.h5", "foreign": base / "foreign.h5"}
    files["truncated"].write_bytes(raw[:len(raw) // 2])
    with h5py.File(files["foreign"], "w") as f:
        f["data"] = np.arange(3)
    files["missing"] = base / "missing.h5"
    return files


BAD = {
    "missing": ([], "does not exist"),
    "truncated": ([], "truncated"),
    "foreign": ([], "not a pfem2mpi checkpoint"),
    "other case": (["--set", "fluid.viscosity=0.002"], "another case: fluid.viscosity"),
}


@pytest.mark.mpi
@pytest.mark.parametrize("n", [1, 2])
@pytest.mark.parametrize("what", sorted(BAD))
def test_bad_checkpoint_clear_error_nothing_overwritten(reference, bad_files, base, what, n):
    out = base / f"ref{n}"
    before = _snapshot(out)
    path = ckpt(reference[1], N) if what == "other case" else bad_files[what]
    extra, message = BAD[what]
    r = run(n, out, "--restart", str(path), *extra, check=False)
    assert r.returncode == 2
    assert message in r.stderr, r.stderr[-2000:]
    assert _snapshot(out) == before


@pytest.mark.mpi
@pytest.mark.parametrize("n", [1, 2])
def test_checkpoint_of_another_mesh(base, tmp_path, n):
    from pfem2mpi import geometry
    mesh = tmp_path / "m.msh"
    params = {"size": 0.04, "cylinder_size": 0.01, "wake_size": 0.02}
    geometry.generate("dfg", params, str(mesh))
    text = open(CASE).read().replace(
        'generator = "dfg"\nparams = { size = 0.02, cylinder_size = 0.004, wake_size = 0.008 }',
        f'file = "{mesh}"')
    case = tmp_path / "case.toml"
    case.write_text(text)
    args = ["--set", "time.dt=0.01", "--quiet"]
    d = tmp_path / "run"
    r = mpirun(n, [str(case), "--out", str(d), "--steps", "2"] + args)
    assert r.returncode == 0, r.stderr[-2000:]
    geometry.generate("dfg", dict(params, size=0.05), str(mesh))     # the file changes
    r = mpirun(n, [str(case), "--out", str(d), "--restart", "latest"] + args)
    assert r.returncode == 2
    assert "written for another mesh" in r.stderr, r.stderr[-2000:]


def _damaged(src, dst, edit):
    shutil.copy(src, dst)
    with h5py.File(dst, "r+") as f:
        edit(f)
    return dst


DAMAGE = {
    # one value's last bit: h5py reads it, only the checksum sees it
    "one bit": (lambda f: f["particles/x"].__setitem__(
        (7, 1), np.frombuffer((np.frombuffer(f["particles/x"][7, 1].tobytes(), np.uint64) ^ 1).tobytes())[0]),
        "particles/x does not match the checksum it was written with"),
    "NaN velocity": (lambda f: f["nodes/velocity"].__setitem__((5, 0), np.nan),
                     "nodes/velocity does not match the checksum"),
    "negative cell": (lambda f: f["particles/cell"].__setitem__(0, -5),
                      "particles/cell does not match the checksum"),
    # without checksums (as written before 2026-12-21): the contents are still checked
    "NaN, no checksums": (lambda f: (f["nodes/velocity"].__setitem__((5, 0), np.nan),
                                     f.__delitem__("checksums")),
                          "nodes/velocity holds values that are not finite"),
    "cell beyond the mesh, no checksums": (lambda f: (f["particles/cell"].__setitem__(-1, 10 ** 9),
                                                      f.__delitem__("checksums")),
                                           "particle cells outside the mesh's 0 .. "),
}


@pytest.mark.mpi
@pytest.mark.parametrize("what, n", [(w, n) for w in sorted(DAMAGE) for n in ([1, 3] if w == "one bit" else [1])])
def test_damaged_checkpoint_contents_are_refused(reference, base, tmp_path, what, n):
    """A checkpoint that h5py reads but whose data changed after it was written (checked on
    another rank count than it was written on), or that holds no state, ends the restart with
    one message before the run directory gets any file."""
    edit, message = DAMAGE[what]
    path = _damaged(ckpt(reference[2], N), tmp_path / "damaged.h5", edit)
    out = tmp_path / "out"
    r = run(n, out, "--restart", str(path), check=False)
    assert r.returncode == 2, r.stderr[-2000:]
    assert message in r.stderr and r.stderr.count("error:") == 1, r.stderr[-2000:]
    assert "Traceback" not in r.stderr
    assert os.listdir(out) == []


@pytest.mark.mpi
def test_checksums_are_partition_independent(reference, base, tmp_path):
    """The checksums of the same state written on 1 and 2 ranks are equal (the data is)."""
    with h5py.File(ckpt(reference[1], N)) as a, h5py.File(ckpt(reference[2], N)) as b:
        sa, sb = dict(a["checksums"].attrs), dict(b["checksums"].attrs)
        assert sorted(sa) == sorted(sb) == sorted(
            ["nodes/acceleration_prev", "nodes/pressure", "nodes/pressure_gradient_prev",
             "nodes/velocity", "nodes/velocity_prev", "particles/cell", "particles/pid", "particles/v", "particles/x"])
        same = [k for k in sa if np.array_equal(a[k][...], b[k][...])]
        assert "particles/pid" in same and "particles/cell" in same
        for k in same:
            assert sa[k] == sb[k], k


def test_checksum_by_hand():
    """h5.checksum: sum of bits(value) (2 k + 1) mod 2^64 over the elements k, any split."""
    from mpi4py import MPI
    from pfem2mpi import h5
    a = np.array([[1.0, -2.5], [3.25, 0.0]])
    bits = a.ravel().view(np.uint64).astype(object)
    want = sum(int(b) * (2 * k + 1) for k, b in enumerate(bits)) % 2 ** 64
    assert h5.checksum(MPI.COMM_SELF, a, 0) == want
    # rows 1.. as a block starting at row 1 of the same dataset: its own share
    share = sum(int(b) * (2 * k + 1) for k, b in enumerate(bits) if k >= 2) % 2 ** 64
    assert h5.checksum(MPI.COMM_SELF, a[1:], 1) == share
    ints = np.array([3, -1], dtype=np.int32)
    assert h5.checksum(MPI.COMM_SELF, ints, 0) == (3 * 1 + (2 ** 64 - 1) * 3) % 2 ** 64


@pytest.mark.mpi
def test_exact_continuation_trapezoidal(base):
    """The trapezoidal pressure gradient keeps no state beyond the checkpoint's (1 rank: bitwise)."""
    trap = ["--set", "solver.pressure_gradient='trapezoidal'", "--set", "checkpoint.every=3"]
    ref, cont = base / "trap_ref", base / "trap_cont"
    run(1, ref, "--steps", "6", *trap)
    run(1, cont, "--restart", ckpt(ref, 3), "--steps", "3", *trap)
    assert_close(forces(ref), forces(cont), 0.0, exact=True)
    fa, fb = read_fields(ref), read_fields(cont)
    for k in ("velocity", "pressure"):
        assert np.array_equal(fa[k], fb[k]), k


@pytest.mark.mpi
def test_exact_continuation_halves_extrapolated(base):
    """With solver.halves_extrapolation the state includes M_L^-1 G p^{n-1}: the checkpoint
    stores it and the restart continues bit for bit (1 rank), as the run without it would not
    (a restart that dropped it: the forces of the first step after differ)."""
    opt = ["--set", "solver.halves_extrapolation=0.5", "--set", "checkpoint.every=3"]  # the default
    ref, cont = base / "halves_ref", base / "halves_cont"
    run(1, ref, "--steps", "6", *opt)
    with h5py.File(ckpt(ref, 3), "r") as f:
        assert bool(f.attrs["has_pi_prev"])
        g = f["nodes/pressure_gradient_prev"][...]
        assert g.shape[1] == 2 and np.abs(g).max() > 0.1
    run(1, cont, "--restart", ckpt(ref, 3), "--steps", "3", *opt)
    assert_close(forces(ref), forces(cont), 0.0, exact=True)
    fa, fb = read_fields(ref), read_fields(cont)
    for k in ("velocity", "pressure"):
        assert np.array_equal(fa[k], fb[k]), k
    # the same checkpoint without the stored field (as a file written before it): not bitwise
    old = base / "halves_old.h5"
    shutil.copy(ckpt(ref, 3), old)
    with h5py.File(old, "r+") as f:
        del f["nodes/pressure_gradient_prev"]
        f.attrs["has_pi_prev"] = False
        del f["checksums"].attrs["nodes/pressure_gradient_prev"]
    lost = base / "halves_lost"
    run(1, lost, "--restart", str(old), "--steps", "3", *opt)
    a, b = forces(ref), forces(lost)
    assert np.abs(a["cl"][3] - b["cl"][3]) > 1e-9 * np.abs(a["cl"]).max()


def test_a_checkpoint_without_the_newer_keys_takes_their_defaults():
    """A case written before mesh.max_cells and initial.pressure existed still matches the same
    case now (the absent keys count as their defaults); one written before solver.viscous,
    solver.boundary_acceleration, solver.viscous_time and solver.halves_extrapolation ran with
    the behaviour of then ("path", "time_derivative", "first_order", 0), so today's defaults
    differ from it and the restart is refused, naming the keys."""
    from pfem2mpi.checkpoint import case_differences
    from pfem2mpi.config import load_case
    new = load_case(os.path.join(ROOT, "cases", "cavity_re100.toml"))
    old = json.loads(json.dumps(new))
    del old["mesh"]["max_cells"], old["initial"]["pressure"]
    assert case_differences(old, new) == []
    del old["solver"]["viscous"], old["solver"]["boundary_acceleration"], old["solver"]["viscous_time"]
    del old["solver"]["halves_extrapolation"]
    assert case_differences(old, new) == [
        "solver.boundary_acceleration: 'time_derivative' in the checkpoint, 'extrapolated' now",
        "solver.halves_extrapolation: 0.0 in the checkpoint, 0.5 now",
        "solver.viscous: 'path' in the checkpoint, 'with_pressure' now",
        "solver.viscous_time: 'first_order' in the checkpoint, 'centred' now"]
    new["solver"]["viscous"], new["solver"]["boundary_acceleration"] = "path", "time_derivative"
    new["solver"]["viscous_time"], new["solver"]["halves_extrapolation"] = "first_order", 0.0
    assert case_differences(old, new) == []


def test_a_restart_may_change_the_linear_solvers():
    from pfem2mpi.checkpoint import case_differences
    from pfem2mpi.config import load_case
    old = load_case(os.path.join(ROOT, "cases", "cavity_re100.toml"))
    new = load_case(os.path.join(ROOT, "cases", "cavity_re100.toml"),
                    ["solver.factorise='never'", 'solver.petsc_options={p_ksp_rtol = 1e-9}',
                     "solver.theta_viscous=0.5"])
    assert case_differences(old, new) == ["solver.theta_viscous: 1.0 in the checkpoint, 0.5 now"]


def test_a_restart_may_change_boundary_values_not_boundary_kinds():
    """The lid's velocity expression may change at a restart (a value mended after it turned
    non-finite); a boundary turned from velocity to pressure, or a new boundary, may not."""
    from pfem2mpi.checkpoint import case_differences
    from pfem2mpi.config import load_case
    old = load_case(os.path.join(ROOT, "cases", "cavity_re100.toml"))
    new = json.loads(json.dumps(old))
    new["boundary"]["lid"]["velocity"] = ["1 - exp(-t)", 0.0]
    assert case_differences(old, new) == []
    del new["boundary"]["lid"]["velocity"]
    new["boundary"]["lid"]["pressure"] = 0.0
    assert case_differences(old, new) == [
        "boundary.lid.pressure: '(absent)' in the checkpoint, 0.0 now",
        f"boundary.lid.velocity: {old['boundary']['lid']['velocity']!r} in the checkpoint, "
        "'(absent)' now"]


def test_gather_rows_puts_rows_in_order_in_place():
    """particles.gather_rows with dst = src: the checkpoint's permutation of a received field
    into the file's order (2 and 3 columns, 1-D, and a rank with no particles)."""
    from pfem2mpi.particles import gather_rows
    a = np.array([[1.0, 10.0], [2.0, 20.0], [3.0, 30.0]])
    assert gather_rows(a, np.array([2, 0, 1]), a) is a
    assert a.tolist() == [[3.0, 30.0], [1.0, 10.0], [2.0, 20.0]]
    c = np.arange(12.0).reshape(4, 3)
    gather_rows(c, np.array([1, 3, 0, 2]), c)
    assert c.tolist() == [[3, 4, 5], [9, 10, 11], [0, 1, 2], [6, 7, 8]]
    b = np.array([5, 6, 7, 8])
    gather_rows(b, np.array([3, 1, 2, 0]), b)
    assert b.tolist() == [8, 6, 7, 5]
    for empty in (np.zeros((0, 3)), np.zeros(0, dtype=np.int64)):
        assert gather_rows(empty, np.zeros(0, dtype=np.int64), empty).shape == empty.shape


def test_route_sends_rows_of_records_and_of_plain_arrays():
    """parallel.Route on one rank: every row stays, in the stable order of its destination
    (here all 0: the rows' own order); grouped=True sends from the array itself."""
    from mpi4py import MPI
    from pfem2mpi.parallel import Route, records
    x = np.arange(12.0).reshape(6, 2)
    rec = records(a=np.arange(6), x=x)
    for grouped in (False, True):
        r = Route(MPI.COMM_SELF, np.zeros(6, dtype=np.int64), grouped=grouped)
        assert r.scount.tolist() == r.rcount.tolist() == [6]
        assert np.array_equal(r.send(x), x) and r.send(x) is not x
        assert np.array_equal(r.send(rec), rec)
        assert np.array_equal(r.send(x[:, 1]), [1.0, 3.0, 5.0, 7.0, 9.0, 11.0])


def test_particle_blocks_give_the_file_order_and_undo_restores_the_particles(cavity_gm):
    """particle_file.ParticleBlocks on one rank: every field in the order by (cell id, particle
    id), and undo() puts the particles back bit for bit in the order they had."""
    from mpi4py import MPI
    from pfem2mpi import particles as P
    from pfem2mpi.particle_file import ParticleBlocks
    m = local_meshes(cavity_gm, 1)[0]
    parts = P.initial_particles(m, 2, np.zeros((len(m.points), 2)))
    rng = np.random.default_rng(3)
    parts.keep(rng.permutation(len(parts)))           # an order that is not the file's
    parts.v[:] = rng.normal(size=parts.v.shape)
    before = {k: getattr(parts, k).copy() for k in P.FIELDS}
    blocks = ParticleBlocks(MPI.COMM_SELF, m, parts, undoable=True)
    want = np.lexsort((before["pid"], m.cell_gid[before["cell"]]))
    assert blocks.lo == 0 and blocks.n == len(want) > 100
    assert np.array_equal(blocks.field("pid"), before["pid"][want])
    assert np.array_equal(blocks.field("cell"), m.cell_gid[before["cell"]][want])
    assert np.array_equal(blocks.field("x"), before["x"][want])
    assert np.array_equal(blocks.field("v"), before["v"][want])
    blocks.undo()
    for k in P.FIELDS:
        assert np.array_equal(getattr(parts, k), before[k]), k


BLOCKS_CHECK = """
import numpy as np
from types import SimpleNamespace
from mpi4py import MPI
from pfem2mpi import particles as P
from pfem2mpi.parallel import block
from pfem2mpi.particle_file import ParticleBlocks
comm = MPI.COMM_WORLD
Nc, n = 30, 200
rng = np.random.default_rng(7)
gcell = rng.integers(0, 20, n)              # no particle in the last rank's block of cells
gpid, gx, gv = rng.permutation(n) + 5, rng.normal(size=(n, 2)), rng.normal(size=(n, 2))
cuts = [0, 120, 200, 200]                   # ... and none on the last rank either
mine = slice(cuts[comm.rank], cuts[comm.rank + 1])
cell_gid = np.roll(np.arange(Nc), 7 * comm.rank)          # each rank numbers the cells its way
local = np.argsort(cell_gid)[gcell[mine]]
parts = P.Particles(len(local), dim=2, x=gx[mine], v=gv[mine], pid=gpid[mine],
                    cell=local.astype(np.int32))
before = {k: getattr(parts, k).copy() for k in P.FIELDS}
blocks = ParticleBlocks(comm, SimpleNamespace(cell_gid=cell_gid, n_cells=Nc), parts, undoable=True)
got = {k: blocks.field(k) for k in P.CHECKPOINT_FIELDS}
lo, hi = block(Nc, comm.size, comm.rank)
inside = bool(((got["cell"] >= lo) & (got["cell"] < hi)).all())
every = comm.gather((blocks.lo, got, inside), root=0)
blocks.undo()
same = all(np.array_equal(getattr(parts, k), before[k]) for k in P.FIELDS)
same = comm.allreduce(same, op=MPI.LAND)
if comm.rank == 0:
    every.sort(key=lambda e: e[0])
    cat = {k: np.concatenate([e[1][k] for e in every]) for k in P.CHECKPOINT_FIELDS}
    want = np.lexsort((gpid, gcell))
    ok = (np.array_equal(cat["cell"], gcell[want]) and np.array_equal(cat["pid"], gpid[want])
          and np.array_equal(cat["x"], gx[want]) and np.array_equal(cat["v"], gv[want]))
    print(f"rows {[len(e[1]['pid']) for e in every]} file order {ok} blocks {all(e[2] for e in every)} "
          f"undone {same} n {blocks.n}")
"""


@pytest.mark.mpi
def test_particle_blocks_on_3_ranks_with_an_empty_one(tmp_path):
    """ParticleBlocks on 3 ranks, the last holding no particle and receiving none (its block of
    cells is empty): the blocks, read in rank order, are the whole set in the file's order,
    every rank's rows lie in its block of cells, and undo() restores every rank's particles."""
    script = tmp_path / "blocks.py"
    script.write_text(BLOCKS_CHECK)
    r = mpirun(3, [], script=script, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "rows [" in r.stdout and "file order True blocks True undone True n 200" in r.stdout, r.stdout
    rows = [int(x) for x in r.stdout.split("rows [")[1].split("]")[0].split(",")]
    assert len(rows) == 3 and rows[2] == 0 and sum(rows) == 200 and min(rows[:2]) > 0, rows
