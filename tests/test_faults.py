"""Bad input and faults, on 1 and 2 ranks: a non-zero exit, one message naming the problem, and
an end well inside BOUND seconds (no hang: the subprocess timeout turns a hang into a failure).

Measured on the 2-core machine: each bad input ends in 2-6 s (Python, PETSc and numba start-up
included); BOUND = 60 s leaves room for a slow CI machine.
"""
import json
import os
import time

import numpy as np
import pytest

from conftest import mpirun

BOUND = 60.0

# Where every rank ends by its own exit status (the errors found on every rank or shared by
# all), Open MPI's mpirun still runs its kill sequence once a process exits non-zero: SIGTERM,
# a 1 s sleep, SIGKILL, another 1 s (odls_base_sigkill_timeout), about 2 s a launch with no
# process left to kill.  Those tests run with the timeout at 0; the tests where one rank fails
# alone and mpirun's SIGTERM ends the others keep the default.
OWN_EXIT = {"OMPI_MCA_odls_base_sigkill_timeout": "0"}

FLUID_TIME = """
[fluid]
density = 1.0
viscosity = 0.01
[time]
dt = 0.02
end = 1.0
"""
WALLS = "[boundary.walls]\nvelocity = [0.0, 0.0]\n"

CAVITY = ('name = "cav"\n[mesh]\ngenerator = "cavity"\nparams = { size = 0.1, wall_size = 0.1 }'
          + FLUID_TIME + "[boundary.lid]\nvelocity = [1.0, 0.0]\n" + WALLS)
SQUARE = '[mesh]\nfile = "square.msh"' + FLUID_TIME + WALLS


def msh(centre, names=True):
    """A unit square cut into 4 triangles around one node (gmsh 2.2 ASCII), all edges 'walls'."""
    phys = '$PhysicalNames\n2\n1 1 "walls"\n2 2 "fluid"\n$EndPhysicalNames\n' if names else ""
    cx, cy = centre
    return ("$MeshFormat\n2.2 0 8\n$EndMeshFormat\n" + phys +
            f"$Nodes\n5\n1 0 0 0\n2 1 0 0\n3 1 1 0\n4 0 1 0\n5 {cx} {cy} 0\n$EndNodes\n"
            "$Elements\n8\n1 1 2 1 1 1 2\n2 1 2 1 2 2 3\n3 1 2 1 3 3 4\n4 1 2 1 4 4 1\n"
            "5 2 2 2 1 1 2 5\n6 2 2 2 1 2 3 5\n7 2 2 2 1 3 4 5\n8 2 2 2 1 4 1 5\n$EndElements\n")


def msh3d(apex):
    """Two tetrahedra sharing the face (0,0,0)-(1,0,0)-(0,1,0), the second with the given apex
    (below the face: a valid mesh; above it: folded), every outer face 'walls' (gmsh 2.2)."""
    ax, ay, az = apex
    tris = [(1, 2, 4), (2, 3, 4), (3, 1, 4), (1, 2, 5), (2, 3, 5), (3, 1, 5)]
    els = [f"{k + 1} 2 2 1 1 {a} {b} {c}" for k, (a, b, c) in enumerate(tris)]
    els += ["7 4 2 2 1 1 2 3 4", "8 4 2 2 1 1 3 2 5"]
    return ("$MeshFormat\n2.2 0 8\n$EndMeshFormat\n"
            '$PhysicalNames\n2\n2 1 "walls"\n3 2 "fluid"\n$EndPhysicalNames\n'
            f"$Nodes\n5\n1 0 0 0\n2 1 0 0\n3 0 1 0\n4 0.2 0.2 1\n5 {ax} {ay} {az}\n$EndNodes\n"
            f"$Elements\n{len(els)}\n" + "\n".join(els) + "\n$EndElements\n")


def edit(text, old, new):
    assert old in text, old
    return text.replace(old, new)


# name: (case text or None, mesh file text or None, extra arguments, message)
BAD = {
    "missing case file": (None, None, [], "does not exist"),
    "case file is a directory": ("<dir>", None, [], "is a directory"),
    "unreadable case file": (b"\xff\xfe\x00binary", None, [], "cannot be read"),
    "malformed TOML": (CAVITY + "\n[time\n", None, [], "malformed TOML"),
    "unknown key": (edit(CAVITY, "viscosity = 0.01", "viscosity = 0.01\ncolour = 1"), None, [],
                    "unknown key(s) ['fluid.colour']"),
    "unknown section": (CAVITY + "\n[fluids]\nx = 1\n", None, [], "unknown section(s) ['fluids']"),
    "wrong type": (edit(CAVITY, "dt = 0.02", 'dt = "fast"'), None, [],
                   "time.dt = 'fast': expected float"),
    "zero density": (edit(CAVITY, "density = 1.0", "density = 0.0"), None, [],
                     "fluid.density = 0.0: must be positive"),
    "negative viscosity": (edit(CAVITY, "viscosity = 0.01", "viscosity = -0.01"), None, [],
                           "fluid.viscosity = -0.01: must be positive"),
    "zero dt": (edit(CAVITY, "dt = 0.02", "dt = 0"), None, [], "time.dt = 0.0: must be positive"),
    "boundary not in mesh": (CAVITY + "\n[boundary.top]\nvelocity = [0, 0]\n", None, [],
                             "case.toml: boundary ['top'] named in the case is not a physical group"),
    "mesh boundary without condition": (
        edit(CAVITY, "[boundary.walls]\nvelocity = [0.0, 0.0]\n", ""), None, [],
        "case.toml: mesh boundary ['walls']"),
    "missing mesh file": (SQUARE, None, [], "square.msh does not exist"),
    "mesh without physical names": (SQUARE, msh((0.5, 0.5), names=False), [], "physical"),
    "inverted element": (SQUARE, msh((1.5, 0.5)), [], "inverted (folded) triangle"),
    "degenerate element": (SQUARE, msh((0.5, 0.0)), [], "degenerate (zero-area) triangle"),
    "truncated mesh file": (SQUARE, "$MeshFormat\n4.1 0 8\n$EndMeshFormat\n$Nodes\n1 3 1 3\n2 1 0 3\n1\n",
                            [], "square.msh' cannot be read by gmsh: Could not read nodes"),
    "expression does not parse": (edit(CAVITY, "velocity = [1.0, 0.0]", "velocity = ['1 +* x', 0]"),
                                  None, [], "boundary.lid.velocity[0] = '1 +* x': does not parse"),
    "expression with unknown name": (
        edit(CAVITY, "velocity = [1.0, 0.0]", "velocity = ['U * y', 0]"), None, [],
        "boundary.lid.velocity[0] = 'U * y': unknown name 'U'"),
    "non-finite boundary value": (edit(CAVITY, "velocity = [1.0, 0.0]", "velocity = ['x/0', 0]"),
                                  None, [], "boundary.lid.velocity[0] = 'x/0' is not finite at "
                                  "(x, y) = (0.9, 1) at t = 0"),
    "non-finite boundary value later": (
        edit(CAVITY, "velocity = [1.0, 0.0]", "velocity = [0, '1/(t - 0.02)']"), None, [],
        "boundary.lid.velocity[1] = '1/(t - 0.02)' is not finite at (x, y) = ("),
    "non-finite initial value": (CAVITY + "\n[initial]\nvelocity = ['log(x - x)', 0]\n", None, [],
                                 "initial.velocity[0] = 'log(x - x)' is not finite at (x, y) = ("),
    "two velocity components on a 3D mesh": (SQUARE, msh3d((0.3, 0.3, -1.0)), [],
                                             "boundary.walls.velocity has 2 components but the "
                                             "mesh"),
    "inverted tetrahedron": (edit(SQUARE, "velocity = [0.0, 0.0]", "velocity = [0, 0, 0]"),
                             msh3d((0.3, 0.3, 0.5)), [], "inverted (folded) tetrahedron"),
    "degenerate tetrahedron": (edit(SQUARE, "velocity = [0.0, 0.0]", "velocity = [0, 0, 0]"),
                               msh3d((0.3, 0.3, 0.0)), [], "degenerate (zero-volume) tetrahedron"),
    "pressure point outside a 3D mesh": (
        edit(SQUARE, "velocity = [0.0, 0.0]", "velocity = [0, 0, 0]")
        + "[forces]\npressure_points = [[0.1, 0.1, 0.1], [5.0, 0.1, 0.1]]\n",
        msh3d((0.3, 0.3, -1.0)), [], "forces.pressure_points[1] = (5, 0.1, 0.1) lies outside the mesh"),
    "oversized mesh": (CAVITY, None, ["--set", "mesh.params.size=1e-5",
                                      "--set", "mesh.params.wall_size=1e-5"],
                       "triangles, more than mesh.max_cells = 5000000: check the sizes"),
    "mesh above max_cells": (CAVITY, None, ["--set", "mesh.max_cells=100"],
                             "mesh.max_cells = 100"),
    "particles min > max": (CAVITY + "\n[particles]\nmin_per_subelement = 3\nmax_per_subelement = 2\n",
                            None, [], "min_per_subelement = 3"),
    "zero particles": (CAVITY + "\n[particles]\nmin_per_subelement = 0\n", None, [],
                       "1 <= min <= max <= 3"),
    "output folder not writable": (CAVITY, None, ["--out", "<file>/sub"], "cannot be written"),
    "mistyped option": (CAVITY, None, ["--stesp", "3"], "unrecognised option(s) --stesp"),
    "one-dash typo": (CAVITY, None, ["-stepz", "3"],
                      "unrecognised option -stepz: did you mean --steps? (options with one dash go to PETSc)"),
    "non-finite end": (CAVITY, None, ["--set", "time.end=inf"], "time.end = inf: expected a finite number"),
    "huge density": (CAVITY, None, ["--set", "fluid.density=1e400"],
                     "fluid.density = inf: expected a finite number"),
    "zero reference": (CAVITY, None, ["--set", "reference.cd_mean=0"],
                       "reference.cd_mean = 0: expected a non-zero number or an interval"),
    "velocity and pressure": (CAVITY, None, ["--set", "boundary.lid.pressure=0"],
                              "boundary.lid: gives both 'velocity' and 'pressure'"),
    "name that is a path": (CAVITY, None, ["--set", "name='../../up'"], "name = '../../up': expected"),
    "bad PETSc option": (CAVITY, None, ["--set", "solver.petsc_options.vel_pc_type='bogus'"],
                         "the viscous solver (vel_) cannot be set up: Unable to find requested PC "
                         "type bogus"),
    # gmsh runs a .geo file's commands (SystemCall: the shell), and a file of an unknown kind
    # as .geo: refused unless the command line says --allow-geo
    ".geo script": (edit(SQUARE, 'file = "square.msh"', 'file = "evil.geo"'),
                    {"evil.geo": 'SystemCall "touch ESCAPED";\n'}, [],
                    "is a gmsh script (.geo), which can run shell commands (SystemCall)"),
    "script of another kind": (edit(SQUARE, 'file = "square.msh"', 'file = "evil.txt"'),
                               {"evil.txt": 'SystemCall "touch ESCAPED";\n'}, [],
                               "is not a gmsh .msh file"),
}


# attempts to run code from a case file (every one must be refused before anything runs)
ESCAPES = {
    "comprehension": "[ q.__class__.__base__.__subclasses__() for q in [()]][0]*0 + 1",
    "attribute": "x.__class__",
    "dunder name": "__builtins__",
    "import": "__import__('os').system('touch ESCAPED')",
    "call of a name not listed": "open('ESCAPED', 'w')",
    "lambda": "(lambda: 1)()",
    "comprehension call": "sum([1 for _ in 'ab'])",
    "keyword": "where(x < 1, 1, y=0)",
}
for _name, _text in ESCAPES.items():
    BAD[f"escape: {_name}"] = (edit(CAVITY, "velocity = [1.0, 0.0]", f"velocity = ['''{_text}''', 0]"),
                               None, [], f"boundary.lid.velocity[0] = {_text!r}: ")


def prepare(tmp_path, what):
    case_text, mesh_text, extra, message = BAD[what]
    case = tmp_path / "case.toml"
    if case_text == "<dir>":
        case.mkdir()
    elif isinstance(case_text, bytes):
        case.write_bytes(case_text)
    elif case_text is not None:
        case.write_text(case_text)
    if isinstance(mesh_text, dict):
        for name, text in mesh_text.items():
            (tmp_path / name).write_text(text)
    elif mesh_text is not None:
        (tmp_path / "square.msh").write_text(mesh_text)
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    extra = [a.replace("<file>", str(blocker)) for a in extra]
    if "--out" not in extra:
        extra = ["--out", str(tmp_path / "out")] + extra
    return case, extra, message


# checked on rank 0 before any parallel work (the case file, the command line, the mesh file's
# kind): one rank shows the message, and two of them ("malformed TOML", "unknown key") also
# run on 2 ranks for the way such an error ends the other ranks; the rest run on 1 and 2 ranks
ONE_RANK = {"non-finite end", "huge density", "zero reference", "velocity and pressure",
            "name that is a path", "one-dash typo", ".geo script", "script of another kind",
            "missing case file", "case file is a directory", "unreadable case file",
            "unknown section", "wrong type", "zero density", "negative viscosity", "zero dt",
            "particles min > max", "zero particles", "expression does not parse",
            "expression with unknown name", "mistyped option"}


@pytest.mark.mpi
@pytest.mark.parametrize("what, n", [(w, n) for w in sorted(BAD)
                                     for n in ([1] if w in ONE_RANK else [1, 2])])
def test_bad_input_ends_with_a_clear_message(tmp_path, what, n):
    case, extra, message = prepare(tmp_path, what)
    t0 = time.perf_counter()
    r = mpirun(n, [str(case)] + extra + ["--steps", "2", "--quiet"], timeout=3 * BOUND, env=OWN_EXIT)
    elapsed = time.perf_counter() - t0
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert message in r.stderr, r.stderr[-2000:]
    assert r.stderr.count("error:") == 1, r.stderr[-2000:]      # one message, from rank 0
    assert "Error   :" not in r.stderr, r.stderr[-2000:]         # nor gmsh's own line
    assert elapsed < BOUND
    assert not os.path.exists(tmp_path / "out" / "forces.png")
    assert not os.path.exists(os.path.join(os.path.dirname(os.path.dirname(__file__)), "ESCAPED"))
    assert "Traceback" not in r.stderr


@pytest.mark.parametrize("what", ["inverted element", "zero dt", "boundary not in mesh", ".geo script"])
def test_check_command_reports_the_same_problems(tmp_path, what):
    case, extra, message = prepare(tmp_path, what)
    r = mpirun(1, ["check", str(case)], timeout=3 * BOUND, env=OWN_EXIT)
    assert r.returncode == 2 and message in r.stderr, r.stderr[-2000:]


def test_negative_steps_refused(tmp_path):
    (tmp_path / "case.toml").write_text(CAVITY)
    r = mpirun(1, [str(tmp_path / "case.toml"), "--out", str(tmp_path / "out"), "--steps", "-1"],
               timeout=3 * BOUND, env=OWN_EXIT)
    assert r.returncode == 2 and "argument --steps: -1: expected a number of steps >= 0" in r.stderr
    assert not (tmp_path / "out").exists()


def _files(d):
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("n", [2])
def test_a_new_run_keeps_an_earlier_one_in_its_folder(tmp_path, n):
    """A second run into a run folder is refused and leaves it as it was (its checkpoints would
    outrank the new ones, and its logs would be cut); --overwrite replaces it; --restart latest
    continues it."""
    (tmp_path / "case.toml").write_text(CAVITY + "[checkpoint]\nevery = 2\n")
    out = tmp_path / "out"
    base = [str(tmp_path / "case.toml"), "--out", str(out), "--quiet"]
    r = mpirun(n, base + ["--steps", "4"], timeout=3 * BOUND)
    assert r.returncode == 0, r.stderr[-2000:]
    before = _files(out)
    assert {"checkpoints/ckpt_00000002.h5", "checkpoints/ckpt_00000004.h5", "steps.csv"} <= set(before)
    r = mpirun(n, base + ["--steps", "1"], timeout=3 * BOUND)
    assert r.returncode == 2, r.stderr[-2000:]
    assert "holds an earlier run (case.toml, steps.csv" in r.stderr and "--overwrite" in r.stderr
    assert r.stderr.count("error:") == 1 and "Traceback" not in r.stderr
    assert _files(out) == before
    r = mpirun(n, base + ["--steps", "1", "--overwrite"], timeout=3 * BOUND)
    assert r.returncode == 0, r.stderr[-2000:]
    assert sorted(os.listdir(out / "checkpoints")) == ["ckpt_00000001.h5"]
    assert len((out / "steps.csv").read_text().splitlines()) == 1 + 1     # header, 1 step
    r = mpirun(n, base + ["--steps", "2", "--restart", "latest"], timeout=3 * BOUND)
    assert r.returncode == 0, r.stderr[-2000:]
    assert sorted(os.listdir(out / "checkpoints")) == ["ckpt_00000002.h5", "ckpt_00000003.h5"]
    # a restart there from an older checkpoint runs that stretch again: the newer checkpoint
    # (which would outrank the new ones) goes, like the rows after step 2
    r = mpirun(n, base + ["--steps", "0", "--restart", str(out / "checkpoints" / "ckpt_00000002.h5"),
                          "--set", "checkpoint.at_end=false"], timeout=3 * BOUND)
    assert r.returncode == 0, r.stderr[-2000:]
    assert sorted(os.listdir(out / "checkpoints")) == ["ckpt_00000002.h5"]
    assert len((out / "steps.csv").read_text().splitlines()) == 1 + 2
    before = _files(out)
    # --overwrite with a mistake found only once the mesh is read: the earlier run stays
    r = mpirun(n, base + ["--steps", "1", "--overwrite", "--set", "forces.pressure_points=[[5.0, 5.0]]"],
               timeout=3 * BOUND)
    assert r.returncode == 2 and "lies outside the mesh" in r.stderr, r.stderr[-2000:]
    assert _files(out) == before


def test_a_case_file_kept_in_the_run_folder(tmp_path):
    """The run does not write its resolved case over the case file itself, nor over another
    case.toml it finds (an earlier run's, or the user's)."""
    (tmp_path / "case.toml").write_text(CAVITY)
    r = mpirun(1, [str(tmp_path / "case.toml"), "--out", str(tmp_path), "--steps", "1", "--quiet"],
               timeout=3 * BOUND)
    assert r.returncode == 2 and "is the output folder's case.toml" in r.stderr, r.stderr[-2000:]
    assert (tmp_path / "case.toml").read_text() == CAVITY
    (tmp_path / "my.toml").write_text(CAVITY)
    (tmp_path / "case.toml").write_text("# notes\n")
    r = mpirun(1, [str(tmp_path / "my.toml"), "--out", str(tmp_path), "--steps", "1", "--quiet"],
               timeout=3 * BOUND)
    assert r.returncode == 2 and "holds an earlier run (case.toml)" in r.stderr, r.stderr[-2000:]
    assert (tmp_path / "case.toml").read_text() == "# notes\n"


@pytest.mark.parametrize("n", [1, 2])
def test_check_command_describes_the_run(tmp_path, n):
    (tmp_path / "case.toml").write_text(CAVITY)
    r = mpirun(n, ["check", str(tmp_path / "case.toml"), "--ranks", "3"], timeout=3 * BOUND)
    assert r.returncode == 0, r.stderr[-2000:]
    out = r.stdout
    assert out.count("case cav: ok") == 1                    # rank 0 only
    nodes, cells = (int(x) for x in
                    __import__("re").search(r"(\d+) nodes, (\d+) triangles", out).groups())
    assert cells > 100 and nodes > 50
    assert "lid" in out and "walls" in out and "no pressure boundary" in out
    assert "dt 0.02, end 1: 50 steps" in out
    cfl = float(__import__("re").search(r"([\d.]+) in the smallest cell", out).group(1))
    assert 0.0 < cfl < 10.0
    assert f"particles: {3 * cells * 2} at the start" in out
    assert "partition for 3 ranks" in out
    # the constant systems' solvers for 3 ranks (below fem.REDUNDANT_MAX_ROWS rows in 2D)
    assert (f"constant systems (solver.factorise = 'auto'): viscous, {2 * nodes} rows: Cholesky, "
            f"factorised once, the whole factor on every rank; pressure, {nodes} rows: "
            "Cholesky, factorised once, the whole factor on every rank") in out, out
    imb = [float(x) for x in __import__("re").search(
        r"of cells ([\d.]+) and of sub-steps ([\d.]+)", out).groups()]
    assert max(imb) < 1.05 and min(imb) >= 1.0
    assert not (tmp_path / "results").exists()               # nothing was run
    assert "warning: solver.pressure_gradient = 'path'" not in out   # max CFL < 5, default scheme


def test_check_command_names_the_solvers_of_factorise_never_and_given_options(tmp_path):
    """`check` on 1 rank: with factorise = "never" both systems' CG (a given rtol shown); with
    PETSc options for a system, those; a 1-rank direct solve is MUMPS's."""
    (tmp_path / "case.toml").write_text(CAVITY)
    case = ["check", str(tmp_path / "case.toml")]
    r = mpirun(1, case + ["--set", "solver.factorise='never'", "--set",
                          "solver.petsc_options={vel_ksp_rtol = 1e-8}"], timeout=3 * BOUND)
    assert r.returncode == 0, r.stderr[-2000:]
    assert ("rows: CG + JACOBI (rtol 1e-08), the preconditioner built once, the upper d x d "
            "blocks stored; pressure, ") in r.stdout, r.stdout
    assert "rows: CG + GAMG (rtol 1e-10), the preconditioner built once\n" in r.stdout, r.stdout
    r = mpirun(1, case + ["--set", 'solver.petsc_options={p_ksp_type = "gmres", p_pc_type = "sor"}'],
               timeout=3 * BOUND)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "rows: Cholesky (MUMPS), factorised once; pressure, " in r.stdout, r.stdout
    assert "rows: as the PETSc options give it (-p_ksp_type gmres, -p_pc_type sor)" in r.stdout


def test_check_command_warns_of_the_path_scheme_at_large_cfl(tmp_path):
    (tmp_path / "case.toml").write_text(CAVITY)
    args = ["check", str(tmp_path / "case.toml"), "--set", "time.dt=0.5"]
    r = mpirun(1, args + ["--set", "solver.pressure_gradient='path'"], timeout=3 * BOUND)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "warning: solver.pressure_gradient = 'path' grows grid-scale waves" in r.stdout
    cfl = float(__import__("re").search(r"([\d.]+) in the smallest cell", r.stdout).group(1))
    assert cfl * 1.5 > 5.0
    r = mpirun(1, args, timeout=3 * BOUND)                    # the default: blend
    assert r.returncode == 0 and "warning: solver.pressure_gradient" not in r.stdout


# ----------------------------------------------------------------------------- faults mid-run
DFG = [os.path.join(os.path.dirname(__file__), "..", "cases", "dfg_2d2.toml"),
       "--set", "mesh.params.size=0.04", "--set", "mesh.params.cylinder_size=0.01",
       "--set", "mesh.params.wake_size=0.02", "--quiet"]


@pytest.mark.mpi
@pytest.mark.parametrize("n", [1, 2])
def test_huge_dt_blows_up_cleanly_with_last_good_checkpoint(tmp_path, n):
    out = tmp_path / "run"
    t0 = time.perf_counter()
    r = mpirun(n, DFG + ["--out", str(out), "--set", "time.dt=0.3", "--steps", "20"],
               timeout=3 * BOUND, env=OWN_EXIT)
    assert time.perf_counter() - t0 < BOUND
    assert r.returncode == 2
    assert "stopped at step 1, t = 0.3: max CFL" in r.stderr and "exceeds time.max_cfl = 40" in r.stderr
    assert "try a smaller time.dt" in r.stderr and "last good step 0" in r.stderr
    assert os.listdir(out / "checkpoints") == ["ckpt_00000000.h5"]
    # and goes on from the last good step with a smaller dt
    r = mpirun(n, DFG + ["--out", str(out), "--set", "time.dt=0.01", "--steps", "2",
                         "--restart", "latest"], timeout=3 * BOUND)
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["steps"] == 2 and abs(s["time"] - 0.02) < 1e-12 and s["dt"] == 0.01


@pytest.mark.mpi
@pytest.mark.parametrize("n", [1, 2])
def test_boundary_value_not_finite_mid_run_saves_the_last_good_step(tmp_path, n):
    """A time-dependent boundary value that turns non-finite at step 3 (t = 0.06) stops the run
    inside the step, on every rank, with the step, the key and the point; the state before
    the step (step 2) is checkpointed, and the run goes on from it with the value mended."""
    (tmp_path / "case.toml").write_text(
        edit(CAVITY, "velocity = [1.0, 0.0]", "velocity = ['1 + 0 * sqrt(0.05 - t)', 0]"))
    out = tmp_path / "run"
    r = mpirun(n, [str(tmp_path / "case.toml"), "--out", str(out), "--steps", "5", "--quiet"],
               timeout=3 * BOUND, env=OWN_EXIT)
    assert r.returncode == 2, r.stderr[-2000:]
    assert ("stopped at step 3, t = 0.06: " in r.stderr
            and "boundary.lid.velocity[0] = '1 + 0 * sqrt(0.05 - t)' is not finite at (x, y) = ("
            in r.stderr), r.stderr[-2000:]
    assert "the last good step 2 (t = 0.04) is saved in" in r.stderr
    assert "try a smaller time.dt" not in r.stderr and "Traceback" not in r.stderr
    assert r.stderr.count("error:") == 1
    assert os.listdir(out / "checkpoints") == ["ckpt_00000002.h5"]
    r = mpirun(n, [str(tmp_path / "case.toml"), "--out", str(out), "--steps", "1", "--quiet",
                   "--restart", "latest", "--set", "boundary.lid.velocity=[1.0, 0.0]"],
               timeout=3 * BOUND)
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["steps"] == 3 and abs(s["time"] - 0.06) < 1e-12


@pytest.mark.mpi
@pytest.mark.parametrize("n", [1, 2])
def test_without_last_good_copy_a_failed_step_leaves_no_checkpoint(tmp_path, n):
    """checkpoint.last_good = false: no copy of the state is kept, so the NaN at step 3 (on the
    last rank) stops the run with its message and the CSVs of steps 1-2, but no checkpoint."""
    out = tmp_path / "run"
    r = mpirun(n, DFG + ["--out", str(out), "--set", "time.dt=0.01", "--steps", "20",
                         "--set", "checkpoint.last_good=false"],
               env={"PFEM2MPI_TEST_HOOK": f"nan:3:{n - 1}", **OWN_EXIT}, timeout=3 * BOUND)
    assert r.returncode == 2
    assert "stopped at step 3, t = 0.03: velocity or pressure is not finite" in r.stderr
    assert "last good step" not in r.stderr
    assert not (out / "checkpoints").exists() or os.listdir(out / "checkpoints") == []
    rows = np.loadtxt(out / "forces_cylinder.csv", delimiter=",", skiprows=1)
    assert rows.shape == (2, 6) and np.isfinite(rows).all()


@pytest.mark.mpi
@pytest.mark.parametrize("n", [1, 2])
def test_nan_stops_with_location_and_checkpoint_of_the_step_before(tmp_path, n):
    out = tmp_path / "run"
    r = mpirun(n, DFG + ["--out", str(out), "--set", "time.dt=0.01", "--steps", "20"],
               env={"PFEM2MPI_TEST_HOOK": f"nan:3:{n - 1}", **OWN_EXIT}, timeout=3 * BOUND)
    assert r.returncode == 2
    assert "stopped at step 3, t = 0.03: velocity or pressure is not finite (NaN/Inf) at mesh node" in r.stderr
    assert "last good step 2" in r.stderr
    assert os.listdir(out / "checkpoints") == ["ckpt_00000002.h5"]
    rows = np.loadtxt(out / "forces_cylinder.csv", delimiter=",", skiprows=1)
    assert rows.shape == (2, 6) and np.isfinite(rows).all()       # flushed, the bad step not in
    # the run goes on from there
    r = mpirun(n, DFG + ["--out", str(out), "--set", "time.dt=0.01", "--steps", "2",
                         "--restart", "latest"], timeout=3 * BOUND)
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads((out / "summary.json").read_text())["steps"] == 4


@pytest.mark.mpi
def test_exception_on_one_rank_ends_the_job_with_its_traceback(tmp_path):
    t0 = time.perf_counter()
    r = mpirun(2, DFG + ["--out", str(tmp_path / "run"), "--set", "time.dt=0.01", "--steps", "50"],
               env={"PFEM2MPI_TEST_HOOK": "raise:3:1"}, timeout=3 * BOUND)
    assert time.perf_counter() - t0 < BOUND
    assert r.returncode != 0
    assert "Traceback (most recent call last)" in r.stderr
    assert "RuntimeError: test hook: rank 1 raises after step 3" in r.stderr


@pytest.mark.mpi
@pytest.mark.parametrize("rank", [0, 1])
def test_failed_write_on_one_rank_ends_the_job_with_one_line(tmp_path, rank):
    """A write that fails on one rank (here a full disk, provoked) ends every rank with exit
    status 2 and one line naming it; the checkpoint written before is complete."""
    out = tmp_path / "run"
    t0 = time.perf_counter()
    r = mpirun(2, DFG + ["--out", str(out), "--set", "time.dt=0.01", "--steps", "50",
                         "--set", "checkpoint.every=2"],
               env={"PFEM2MPI_TEST_HOOK": f"disk_full:3:{rank}"}, timeout=3 * BOUND)
    assert time.perf_counter() - t0 < BOUND
    assert r.returncode == 2, r.stderr[-2000:]
    assert f"pfem2mpi: error: rank {rank}: No space left on device: " in r.stderr
    assert r.stderr.count("error:") == 1 and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert sorted(os.listdir(out / "checkpoints")) == ["ckpt_00000002.h5"]
    r = mpirun(2, DFG + ["--out", str(out), "--set", "time.dt=0.01", "--steps", "1",
                         "--restart", "latest"], timeout=3 * BOUND)
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads((out / "summary.json").read_text())["steps"] == 3


def test_error_line_is_one_write_after_stdout(monkeypatch):
    """An error reaches stderr in one write, after stdout is flushed: mpirun forwards the two
    streams separately, and a progress line once landed between an error and its newline."""
    import sys

    from pfem2mpi.cli import error_line
    events = []

    class Stream:
        def __init__(self, name):
            self.name = name

        def write(self, text):
            events.append((self.name, text))

        def flush(self):
            events.append((self.name, "flush"))
    monkeypatch.setattr(sys, "stdout", Stream("out"))
    monkeypatch.setattr(sys, "stderr", Stream("err"))
    error_line("pfem2mpi: error: x = 1: expected 2")
    assert events == [("out", "flush"), ("err", "pfem2mpi: error: x = 1: expected 2\n"), ("err", "flush")]


def test_a_failed_write_keeps_the_old_file_and_leaves_no_tmp(tmp_path):
    """io.replacing (case.toml, summary.json, the CSV logs, forces.png): a write that fails
    midway leaves the file as it was and no temporary file beside it."""
    from pfem2mpi import io
    p = tmp_path / "summary.json"
    p.write_text("old")
    with pytest.raises(TypeError):
        io.write_atomic(str(p), 5)                 # fails inside the write
    assert p.read_text() == "old" and os.listdir(tmp_path) == ["summary.json"]
    io.write_atomic(str(p), "new")
    assert p.read_text() == "new" and os.listdir(tmp_path) == ["summary.json"]
