"""Small MPI helpers: rank-0 printing, errors raised together on every rank, ghosted vectors."""
import sys

from mpi4py import MPI
from petsc4py import PETSc


class RunError(RuntimeError):
    """An error that every rank raises together (the message is the same everywhere)."""


def log(comm, *args):
    """Print on rank 0 only."""
    if comm.rank == 0:
        print(*args, flush=True)


def on_root(comm, fn, *args, **kwargs):
    """Run fn on rank 0; if it raises, raise RunError with its message on *every* rank.

    Returns fn's result on rank 0 and None elsewhere.
    """
    result, err = None, None
    if comm.rank == 0:
        try:
            result = fn(*args, **kwargs)
        except Exception as e:  # noqa: BLE001 - reported to all ranks
            err = f"{type(e).__name__}: {e}" if not isinstance(e, (RunError, ValueError)) else str(e)
    err = comm.bcast(err, root=0)
    if err is not None:
        raise RunError(err)
    return result


def check_all(comm, ok, message):
    """Collective check: if any rank has ok False, every rank raises RunError with the first message."""
    msgs = comm.allgather(None if ok else message)
    bad = [m for m in msgs if m is not None]
    if bad:
        raise RunError(bad[0])


def ghost_vec(comm, n_own, n_global, ghosts, bs=1):
    """A PETSc ghosted vector: local form = owned entries then the ghost nodes (block size bs)."""
    return PETSc.Vec().createGhost(ghosts, size=(n_own * bs, n_global * bs), bsize=bs, comm=comm)


def update_ghosts(vec):
    """Copy owner values to the ghost copies."""
    vec.ghostUpdate(addv=PETSc.InsertMode.INSERT, mode=PETSc.ScatterMode.FORWARD)


def sum_ghosts(vec):
    """Add ghost contributions into the owners, then refresh the ghost copies."""
    vec.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
    vec.ghostUpdate(addv=PETSc.InsertMode.INSERT, mode=PETSc.ScatterMode.FORWARD)


def abort_on_exception(comm=MPI.COMM_WORLD):
    """Install an excepthook that prints the traceback of the failing rank and aborts all ranks."""
    default = sys.excepthook

    def hook(typ, value, tb):
        default(typ, value, tb)
        sys.stderr.flush()
        if comm.size > 1:
            comm.Abort(1)

    sys.excepthook = hook
