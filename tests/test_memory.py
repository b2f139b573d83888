"""memory.held_bytes: hand-counted bytes of arrays and matrices, each buffer once."""
import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from pfem2mpi.memory import held_bytes, held_mb


class Box:
    pass


def test_held_bytes_counts_each_buffer_once():
    a = np.zeros((100, 3))                  # 2400 bytes
    b = Box()
    b.x, b.view, b.d = a, a[10:20, :2], {"i": np.zeros(7, dtype=np.int32), "same": a}   # + 28
    b.nested = [Box()]
    b.nested[0].y = np.ones(5, dtype=np.int8)                                          # + 5
    assert held_bytes(b, set()) == 2400 + 28 + 5
    seen = set()
    assert held_bytes(a, seen) == 2400 and held_bytes(b, seen) == 33      # a counted once


def test_held_bytes_of_an_aij_matrix():
    import scipy.sparse as sp
    n = 10                                  # tridiagonal: 3 n - 2 entries, given as CSR (as fem does)
    T = sp.diags([1.0, 2.0, 1.0], [-1, 0, 1], shape=(n, n)).tocsr()
    A = PETSc.Mat().createAIJ([n, n], csr=(T.indptr.astype(PETSc.IntType),
                                           T.indices.astype(PETSc.IntType), T.data),
                              comm=MPI.COMM_SELF)
    A.assemble()
    idx = np.dtype(PETSc.IntType).itemsize
    assert held_bytes(A, set()) == (3 * n - 2) * (8 + idx) + n * idx
    parts = held_mb([("m", {"A": A}), ("again", [A])])
    assert parts["m"] * 2 ** 20 == (3 * n - 2) * (8 + idx) + n * idx and parts["again"] == 0
    A.destroy()


def test_held_bytes_of_an_sbaij_matrix():
    """SBAIJ (the 3D viscous system): values of the stored blocks, one column index a block."""
    import scipy.sparse as sp
    nb, bs = 5, 2                           # block tridiagonal: upper part nb + nb - 1 blocks
    T = sp.triu(sp.kron(sp.diags([1.0, 4.0, 1.0], [-1, 0, 1], shape=(nb, nb)),
                        np.ones((bs, bs)))).tocsr().tobsr(blocksize=(bs, bs))
    A = PETSc.Mat().createSBAIJ(size=nb * bs, bsize=bs, csr=(T.indptr.astype(PETSc.IntType),
                                T.indices.astype(PETSc.IntType), T.data.ravel()), comm=MPI.COMM_SELF)
    A.assemble()
    idx = np.dtype(PETSc.IntType).itemsize
    blocks = 2 * nb - 1
    assert A.getInfo()["nz_allocated"] == blocks * bs * bs
    assert held_bytes(A, set()) == blocks * bs * bs * 8 + (blocks + nb) * idx
    A.destroy()
