"""Moving particles to the rank that owns their cell, with neighbour-only messages.

A particle to send has status MIGRATE (it stands in a ghost cell, its integration to finish on
the owner) or UNLOCATED (its new position lies beyond this rank's cells; the owner of the last
cell reached continues the walk).  Messages carry mesh (global) cell ids and global particle
ids, so nothing depends on either side's local numbering.  Rounds repeat, hop after hop, until a
global count of particles in flight is zero.
"""
import time

import numpy as np
from mpi4py import MPI

from .particles import ACTIVE, GONE, MIGRATE, UNLOCATED, Particles
from .parallel import RunError

# Errors found on one rank only are RuntimeErrors (not RunError, which every rank raises
# together): the excepthook installed by the CLI then aborts all ranks instead of hanging.

def wire(d):
    """The message record of one particle in d dimensions."""
    return np.dtype([("x", "f8", d), ("v", "f8", d), ("pid", "i8"), ("gcell", "i8"),
                     ("nsub", "i2"), ("ntot", "i2"), ("status", "i1")])


class Migrator:
    """Neighbour lists and the global -> local cell map of one rank."""

    def __init__(self, mesh):
        self.mesh = mesh
        self.comm = mesh.comm
        self.nbrs = [int(r) for r in mesh.neighbours]
        self.wire = wire(mesh.dim)
        self._order = np.argsort(mesh.cell_gid).astype(np.int32)
        self._sorted = mesh.cell_gid[self._order]
        self.sent_total = 0      # particles sent, their bytes, exchange rounds (this process)
        self.bytes_total = 0
        self.rounds_total = 0
        self.seconds = 0.0       # time spent in exchanges (and waiting for other ranks)
        self.wait_seconds = 0.0  # of which the estimated wait: the slowest rank's integration
                                 # time in each round minus this rank's

    def local_cell(self, gcell):
        pos = np.searchsorted(self._sorted, gcell)
        pos = np.minimum(pos, len(self._sorted) - 1)
        if not (self._sorted[pos] == gcell).all():
            bad = gcell[self._sorted[pos] != gcell][0]
            raise RuntimeError(f"rank {self.comm.rank} received a particle in mesh cell {bad}, "
                           "which is not in its local mesh")
        return self._order[pos]

    def exchange(self, parts):
        """One round: send flagged particles to their cells' owners; returns the number sent."""
        mesh = self.mesh
        go = (parts.status == MIGRATE) | (parts.status == UNLOCATED)
        idx = np.flatnonzero(go)
        dest = mesh.cell_owner[parts.cell[idx]]
        if len(idx) and not np.isin(dest, self.nbrs).all():
            raise RuntimeError(f"rank {self.comm.rank}: particle bound for rank "
                           f"{dest[~np.isin(dest, self.nbrs)][0]}, not a neighbour")
        out = np.empty(len(idx), dtype=self.wire)
        out["x"], out["v"], out["ntot"] = parts.x[idx], parts.v[idx], parts.ntot[idx]
        out["pid"], out["gcell"] = parts.pid[idx], mesh.cell_gid[parts.cell[idx]]
        out["nsub"], out["status"] = parts.nsub[idx], parts.status[idx]

        counts = {r: int((dest == r).sum()) for r in self.nbrs}
        incoming = {r: np.zeros(1, dtype=np.int64) for r in self.nbrs}
        reqs = [self.comm.Irecv(incoming[r], source=r, tag=11) for r in self.nbrs]
        reqs += [self.comm.Isend(np.array([counts[r]], dtype=np.int64), dest=r, tag=11)
                 for r in self.nbrs]
        MPI.Request.Waitall(reqs)
        bufs = {r: np.empty(int(incoming[r][0]), dtype=self.wire) for r in self.nbrs}
        sends = {r: np.ascontiguousarray(out[dest == r]) for r in self.nbrs}
        reqs = [self.comm.Irecv([bufs[r].view(np.uint8), MPI.BYTE], source=r, tag=12)
                for r in self.nbrs]
        reqs += [self.comm.Isend([sends[r].view(np.uint8), MPI.BYTE], dest=r, tag=12)
                 for r in self.nbrs]
        MPI.Request.Waitall(reqs)

        got = np.concatenate([bufs[r] for r in self.nbrs]) if self.nbrs else np.empty(0, self.wire)
        parts.status[idx] = GONE        # removed once, after the last round (run)
        if len(got):
            status = np.where(got["status"] == UNLOCATED, UNLOCATED, ACTIVE)
            parts.extend(Particles(len(got), x=got["x"], v=got["v"], ntot=got["ntot"],
                                   pid=got["pid"], cell=self.local_cell(got["gcell"]),
                                   nsub=got["nsub"], status=status))
        self.sent_total += len(idx)
        self.bytes_total += self.wire.itemsize * len(idx)
        return len(idx)

    def run(self, parts, integrate):
        """Alternate `integrate(parts)` and exchanges until no rank has a particle in flight.
        The particles sent away are left in place with status GONE (the kernels skip them) and
        the received ones appended, so that a round costs the particles that move, not a copy
        of the whole set; the caller removes the GONE ones once (with the outflow)."""
        rounds = 0
        while True:
            t0 = time.perf_counter()
            integrate(parts)
            t1 = time.perf_counter()
            sent = self.exchange(parts)
            rounds += 1
            # one collective for both: is any particle still in flight, and how long did the
            # slowest rank integrate (the rest of this rank's time here is waiting for it)
            flags = np.array([sent, t1 - t0], dtype=np.float64)
            self.comm.Allreduce(MPI.IN_PLACE, flags, op=MPI.MAX)
            done = flags[0] == 0
            self.wait_seconds += flags[1] - (t1 - t0)
            self.seconds += time.perf_counter() - t1
            if done:
                break
            if rounds > 1000:
                raise RunError("particle migration did not settle after 1000 rounds")
        self.rounds_total += rounds
        return rounds
