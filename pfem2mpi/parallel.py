"""Small MPI helpers: rank-0 printing, errors raised together on every rank, ghosted vectors."""
import os
import sys

import numpy as np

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


def raise_first(comm, first):
    """Collective, like check_all but independent of the rank count: `first` is None or
    (mesh id, message) on each rank; if any rank has one, every rank raises RunError with the
    message of the smallest id."""
    got = [f for f in comm.allgather(first) if f is not None]
    if got:
        raise RunError(min(got)[1])


def ghost_vec(comm, n_own, n_global, ghosts, bs=1):
    """A PETSc ghosted vector: local form = owned entries then the ghost nodes (block size bs)."""
    return PETSc.Vec().createGhost(ghosts, size=(n_own * bs, n_global * bs), bsize=bs, comm=comm)


# ghost exchanges since start-up (march resets them at the loop's start): the number of
# scatters (one message per neighbour each) and the values per ghost node they carried (a
# scalar field 1, a vector d); summary.json's "halo" gives them per step (the README's model)
GHOST_EXCHANGES = {"forward": 0, "reverse": 0, "forward_values": 0, "reverse_values": 0}


def _count(mode, vec):
    GHOST_EXCHANGES[mode] += 1
    GHOST_EXCHANGES[mode + "_values"] += vec.getBlockSize()


def update_ghosts(vec):
    """Copy owner values to the ghost copies."""
    vec.ghostUpdate(addv=PETSc.InsertMode.INSERT, mode=PETSc.ScatterMode.FORWARD)
    _count("forward", vec)


def sum_ghosts(vec):
    """Add ghost contributions into the owners, then refresh the ghost copies."""
    vec.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
    vec.ghostUpdate(addv=PETSc.InsertMode.INSERT, mode=PETSc.ScatterMode.FORWARD)
    _count("reverse", vec)
    _count("forward", vec)


def abort_on_exception(comm=MPI.COMM_WORLD):
    """Install an excepthook that aborts all ranks when one rank fails alone: a failed write (an
    OSError: a full disk, a folder taken away) with one line naming it, exit status 2; anything
    else (a bug) with its traceback, status 1.  Whatever was written before stays complete
    (files are written under a temporary name and renamed)."""
    default = sys.excepthook

    def hook(typ, value, tb):
        if issubclass(typ, OSError):
            what = f"{value.strerror}: {value.filename!r}" if value.strerror else str(value)
            sys.stdout.flush()
            sys.stderr.write(f"pfem2mpi: error: rank {comm.rank}: {what} (the outputs and "
                             "checkpoints written before it are complete)\n")
            sys.stderr.flush()
            comm.Abort(2)
        default(typ, value, tb)
        sys.stderr.flush()
        if comm.size > 1:
            comm.Abort(1)

    sys.excepthook = hook


# ----------------------------------------------------------------------------- block distribution
# Checkpoints and outputs are stored in the mesh (file) numbering, rank-count independent.  For
# parallel I/O the global index range [0, n) is cut into one contiguous block per rank; records
# are moved to the rank of their block with `exchange`, and each rank writes or reads its block.
def block(n, size, rank):
    """[lo, hi) of rank's block of n items."""
    return n * rank // size, n * (rank + 1) // size


def block_rank(ids, n, size):
    """The rank whose block holds each index in ids."""
    starts = np.array([block(n, size, r)[0] for r in range(size)] + [n])
    return np.searchsorted(starts, ids, side="right") - 1


def records(**arrays):
    """A structured array with one field per keyword array (same length; trailing dims kept)."""
    n = len(next(iter(arrays.values())))
    dt = np.dtype([(k, a.dtype, a.shape[1:]) for k, a in arrays.items()])
    out = np.empty(n, dtype=dt)
    for k, a in arrays.items():
        out[k] = a
    return out


class Route:
    """Rows to send to the ranks dest[i] (collective), worked out once for several arrays of the
    same rows: the stable sending order and the counts to and from every rank.  grouped=True:
    dest is non-decreasing (the rows already grouped by destination), so the rows are sent
    from the arrays themselves, not from a reordered copy.  send(data) moves one array's rows."""

    def __init__(self, comm, dest, grouped=False):
        self.comm = comm
        self.order = None if grouped else np.argsort(dest, kind="stable")
        self.scount = np.bincount(dest, minlength=comm.size).astype(np.int64)
        self.rcount = np.array(comm.alltoall(self.scount.tolist()), dtype=np.int64)

    def send(self, data):
        """The rows of data (a structured array of records, or any array) this rank receives,
        grouped by source rank in rank order, each group in its sender's order."""
        send = np.ascontiguousarray(data if self.order is None else data[self.order])
        recv = np.empty((int(self.rcount.sum()),) + data.shape[1:], dtype=data.dtype)
        isz = data.dtype.itemsize * int(np.prod(data.shape[1:], dtype=np.int64))
        sb, rb = self.scount * isz, self.rcount * isz
        sdisp = np.concatenate([[0], np.cumsum(sb)[:-1]])
        rdisp = np.concatenate([[0], np.cumsum(rb)[:-1]])
        self.comm.Alltoallv([send.reshape(-1).view(np.uint8), (sb.tolist(), sdisp.tolist()), MPI.BYTE],
                            [recv.reshape(-1).view(np.uint8), (rb.tolist(), rdisp.tolist()), MPI.BYTE])
        return recv


def exchange(comm, dest, data):
    """Send record data[i] to rank dest[i] (collective); returns the records this rank receives
    (Route.send's order)."""
    return Route(comm, dest).send(data)


def fetch(comm, ids, lo, values):
    """Values at global indices ids, each rank holding values[i] for index lo + i of its block
    (block(n, size, rank) with n the global length).  Returns values for ids, in ids' order."""
    n = comm.allreduce(len(values), op=MPI.SUM)
    req = records(id=np.asarray(ids, dtype=np.int64), at=np.arange(len(ids), dtype=np.int64),
                  rank=np.full(len(ids), comm.rank, dtype=np.int64))
    got = exchange(comm, block_rank(req["id"], n, comm.size), req)
    reply = records(at=got["at"], value=values[got["id"] - lo])
    back = exchange(comm, got["rank"], reply)
    out = np.empty((len(ids),) + values.shape[1:], dtype=values.dtype)
    out[back["at"]] = back["value"]
    return out


def rss_mb():
    """This process's resident memory now, MB (Linux /proc/self/statm; 0 where it is missing)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20
    except (OSError, ValueError):
        return 0.0


def peak_rss_mb():
    """This process's peak resident memory so far, MB (Linux reports ru_maxrss in KB)."""
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def release_freed_memory():
    """Hand the heap's freed pages back to the system (glibc malloc_trim; nothing elsewhere).
    Freed memory is otherwise kept by the process, and what the set-up frees (the serial read's
    checks on rank 0, the DMPlex, the factorisations' work) is not reused by the run's large
    arrays, which numpy maps separately: on DFG 3D-1Z (267k tetrahedra, 2 ranks) the resident
    size after the mesh was 619 / 360 MB per rank, 268 / 220 MB after the trim.  (It lowers the
    resident size, not the peak already reached.)"""
    import ctypes
    import ctypes.util
    try:
        ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
