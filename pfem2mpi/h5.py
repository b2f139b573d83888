"""HDF5 files written together by all ranks, each rank writing its block of every dataset.

With an MPI build of h5py (Debian's python3-h5py-mpi, selected under mpirun) every rank opens
the file with the mpio driver and writes its own slab; otherwise the blocks are gathered on
rank 0, which writes them.  Creating datasets and attributes is collective: every rank calls
every method with the same names, shapes and attribute values.
Reading needs no coordination: every rank opens the file read-only and reads its slab.
"""
import h5py
import numpy as np


def mpi_io(comm):
    return comm.size > 1 and h5py.get_config().mpi


class Writer:
    def __init__(self, comm, path, mode="w"):
        self.comm = comm
        self.mpi = mpi_io(comm)
        self.f = None
        if self.mpi:
            self.f = h5py.File(path, mode, driver="mpio", comm=comm)
        elif comm.rank == 0:
            self.f = h5py.File(path, mode)

    def attrs(self, obj="/", **values):
        if self.f is not None:
            a = self.f.require_group(obj).attrs if obj != "/" else self.f.attrs
            for k, v in values.items():
                a[k] = v

    def block(self, name, lo, data):
        """Dataset `name` over all ranks: this rank's rows go to [lo, lo + len(data)); the blocks
        of the ranks tile [0, n) in rank order."""
        n = self.comm.allreduce(len(data))
        shape, dtype = (n,) + data.shape[1:], data.dtype
        if self.mpi:
            ds = self.f.create_dataset(name, shape, dtype=dtype)
            if len(data):
                ds[lo:lo + len(data)] = data
            return
        parts = self.comm.gather((lo, data), root=0)
        if self.comm.rank == 0:
            ds = self.f.create_dataset(name, shape, dtype=dtype)
            for lo_r, d in parts:
                if len(d):
                    ds[lo_r:lo_r + len(d)] = d

    def root(self, name, data=None):
        """Dataset `name` whose data only rank 0 has (None elsewhere)."""
        meta = self.comm.bcast((data.shape, data.dtype) if self.comm.rank == 0 else None, root=0)
        if self.f is not None:
            ds = self.f.create_dataset(name, meta[0], dtype=meta[1])
            if self.comm.rank == 0 and data.size:
                ds[...] = data

    def delete(self, name):
        if self.f is not None and name in self.f:
            del self.f[name]

    def names(self, group):
        """Member names of a group (the same on every rank)."""
        out = sorted(self.f[group]) if (self.f is not None and group in self.f) else []
        return self.comm.bcast(out, root=0)

    def close(self):
        if self.f is not None:
            self.f.close()
            self.f = None


CHECKSUM_ROWS = 1 << 18


def checksum(comm, data, lo):
    """Collective: a checksum of a dataset whose rows [lo, lo + len(data)) this rank holds, the
    same for every split of the rows among ranks (so a file written on N ranks is checked on M):
    the sum over elements of bits(value) * (2 k + 1) modulo 2^64, k the element's index in the
    whole dataset, bits the 64-bit pattern of a float64 or of an integer widened to int64.
    Catches a damaged block of a checkpoint that h5py still reads (a flipped byte of data)."""
    a = np.asarray(data)
    width = int(np.prod(a.shape[1:], dtype=np.int64))
    total = np.zeros(1, dtype=np.uint64)      # (an array: its sums wrap without a warning)
    for r0 in range(0, len(a), CHECKSUM_ROWS):
        rows = a[r0:r0 + CHECKSUM_ROWS].reshape(-1, width)
        if rows.dtype == np.float64:
            bits = np.ascontiguousarray(rows).view(np.uint64)
        else:
            bits = rows.astype(np.int64).view(np.uint64)
        k = np.arange((lo + r0) * width, (lo + r0 + len(rows)) * width, dtype=np.uint64)
        total += np.sum(bits.ravel() * (k * np.uint64(2) + np.uint64(1)), dtype=np.uint64)
    from mpi4py import MPI
    comm.Allreduce(MPI.IN_PLACE, total, op=MPI.SUM)
    return int(total[0])


def read_block(ds, lo, hi):
    """Rows [lo, hi) of a dataset as a numpy array."""
    if hi <= lo:
        return np.zeros((0,) + ds.shape[1:], dtype=ds.dtype)
    return ds[lo:hi]
