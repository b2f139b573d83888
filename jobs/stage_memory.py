"""Resident memory each stage of a step adds above the resident size before it, per rank:
before every stage the heap's freed pages are handed back (parallel.release_freed_memory) and
the kernel's high-water mark is reset (/proc/self/clear_refs, Linux), after it VmHWM is read,
so numba's and PETSc's own allocations count too (tracemalloc sees numpy's only).

    mpirun -n 2 python jobs/stage_memory.py CASE.toml [--steps 21] [--set section.key=value ...]

Prints, per stage, the largest rise over the steps and the absolute peak, for every rank.
Set-up (build_operators) and a checkpoint of the last state are measured the same way.  Linux
only."""
import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from mpi4py import MPI  # noqa: E402

from pfem2mpi import config, particles as P, run as R, solver as SV  # noqa: E402
from pfem2mpi.mesh import load_mesh  # noqa: E402
from pfem2mpi.parallel import release_freed_memory, rss_mb  # noqa: E402

STAGES = ("acceleration", "streamlines", "projection", "viscous", "pressure", "correction")


def high_water_mb():
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM"):
                return int(line.split()[1]) / 1024.0
    return 0.0


def reset_high_water():
    release_freed_memory()
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")


def measured(rec, name, fn):
    def wrapper(*args, **kwargs):
        reset_high_water()
        before = rss_mb()
        out = fn(*args, **kwargs)
        rise, peak = rec.get(name, (0.0, 0.0))
        rec[name] = (max(rise, high_water_mb() - before), max(peak, high_water_mb()))
        return out
    return wrapper


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("case")
    ap.add_argument("--steps", type=int, default=21,
                    help="21: includes particle sorts (every solver.SORT_EVERY steps)")
    ap.add_argument("--set", action="append", default=[])
    a = ap.parse_args()
    comm = MPI.COMM_WORLD
    case = config.load_case(a.case, a.set)
    R.warmup(comm)
    mesh = load_mesh(comm, case)
    if mesh.dim == 3:
        R.warmup(comm, 3)
    rec = {}
    SV.build_operators = measured(rec, "set-up (operators)", SV.build_operators)
    solver = SV.Solver(mesh, case)
    s = solver.initial_state()
    for name in STAGES:
        setattr(solver, name, measured(rec, name, getattr(solver, name)))
    P.reseed = measured(rec, "reseed", P.reseed)
    sort = P.Particles.sort
    P.Particles.sort = measured(rec, "sort", sort)
    for _ in range(a.steps):
        solver.step(s)
    # and a checkpoint of the last state (written to a temporary folder, then removed)
    import shutil
    import tempfile
    from pfem2mpi import checkpoint as CK
    tmp = comm.bcast(tempfile.mkdtemp(prefix="stage_memory_") if comm.rank == 0 else None)
    P.Particles.sort = sort     # the write sorts: a measured sort inside would reset its peak
    measured(rec, "checkpoint write", CK.write)(comm, tmp, mesh, solver, s, case, {}, 1)
    if comm.rank == 0:
        shutil.rmtree(tmp)
    solver.ops.destroy()
    every = comm.gather(rec)
    if comm.rank == 0:
        print(f"{'stage':24s}" + "".join(f"  rank {r}: rise / peak MB" for r in range(comm.size)))
        for name in rec:
            print(f"{name:24s}" + "".join(f"  {e[name][0]:9.1f} / {e[name][1]:7.1f}      "
                                          for e in every))


if __name__ == "__main__":
    main()
