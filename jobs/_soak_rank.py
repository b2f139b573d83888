"""One MPI rank of a jobs/soak.py run: `python jobs/_soak_rank.py CASE ...` is `python -m pfem2mpi
CASE ...` with a cheap phase log.

If SOAK_PHASE_DIR is set, every rank appends lines `<seconds since start> <phase>` to
SOAK_PHASE_DIR/rank<r>.phase (one os.write per line on an O_APPEND descriptor: cheap enough not to
change the timing much) around the start-up stages of run.run(): io.check_writable, the numba
warm-up, the mesh (mesh_source, read_gmsh and its gmsh calls, metis_partition, split, to_dmplex),
Solver(...) and
io.prepare; then "main returned N" and, from a Python atexit handler, "atexit" (a C-level exit()
or a signal death skips both).  With jobs/soak_exit_trace.c preloaded, a non-zero exit() also
writes the Python stacks of every thread to rank<r>.pystack (faulthandler on SIGUSR2).
"""
import atexit
import os
import sys
import time

T0 = time.perf_counter()


def _rank():
    for k in ("OMPI_COMM_WORLD_RANK", "PMIX_RANK", "PMI_RANK"):
        if k in os.environ:
            return int(os.environ[k])
    return 0


_fd = None
if os.environ.get("SOAK_PHASE_DIR"):
    _fd = os.open(os.path.join(os.environ["SOAK_PHASE_DIR"], f"rank{_rank()}.phase"),
                  os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)


def phase(text):
    if _fd is not None:
        os.write(_fd, f"{time.perf_counter() - T0:9.4f} {text}\n".encode())


def wrap(module, name, label=None):
    fn = getattr(module, name)
    label = label or name

    def wrapped(*a, **k):
        phase(f"{label} begin")
        try:
            r = fn(*a, **k)
        except BaseException as e:
            phase(f"{label} raised {type(e).__name__}: {str(e)[:200]!r}")
            raise
        phase(f"{label} end")
        return r

    setattr(module, name, wrapped)


def main():
    phase(f"start pid {os.getpid()}")
    if _fd is not None:
        # jobs/soak_exit_trace.c raises SIGUSR2 in a non-zero exit(): the Python stacks
        import faulthandler
        import signal
        global _stacks
        _stacks = open(os.path.join(os.environ["SOAK_PHASE_DIR"], f"rank{_rank()}.pystack"), "a")
        faulthandler.register(signal.SIGUSR2, file=_stacks, all_threads=True)
    atexit.register(phase, "atexit")
    from pfem2mpi import _warmup, cli, io, mesh, run
    phase("imported")
    if _fd is not None:
        wrap(io, "check_writable")
        wrap(io, "prepare")
        wrap(run, "warmup")
        wrap(_warmup, "run", "warmup.kernels")
        wrap(run, "load_mesh")
        for name in ("mesh_source", "read_gmsh", "metis_partition", "split", "to_dmplex"):
            wrap(mesh, name, f"mesh.{name}")
        import gmsh
        from pfem2mpi import geometry
        wrap(geometry, "_gmsh_initialized", "geometry._gmsh_initialized")
        for name in ("initialize", "finalize", "open", "clear"):
            wrap(gmsh, name, f"gmsh.{name}")
        wrap(gmsh.model, "list", "gmsh.model.list")
        wrap(gmsh.model.mesh, "getNodes", "gmsh.model.mesh.getNodes")
        wrap(run, "Solver")
        wrap(cli, "main")
    rc = cli.main(sys.argv[1:])
    phase(f"main returned {rc}")
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
