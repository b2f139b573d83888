"""The particles in a file's order, for the checkpoints and the XDMF particle series: sorted by
cell (mesh id), then id, and cut into one block per rank (the ranks of the cells' blocks,
parallel.block), so that a file is the same for every rank count."""
import numpy as np

from . import particles as P
from .parallel import Route, block_rank


class ParticleBlocks:
    """The particles on their way to a file (collective): each field goes to the rank of its
    cell's block and into the file's order one at a time, without a copy of the particle set.
    The particles are grouped by destination in place (so that they are sent from their own
    arrays) and each received field is put in the file's order in place; the caller puts the
    particles back: undo() (undoable=True) restores their order exactly, or Particles.sort.
    (Records of all the fields and their copies stood 200 MB a rank above the step's peak on
    the 260k-node 2D mesh, 180 MB on DFG 3D-1Z's shipped mesh.)"""

    def __init__(self, comm, mesh, parts, undoable=False):
        self.mesh, self.parts = mesh, parts
        dest = block_rank(mesh.cell_gid[parts.cell], mesh.n_cells, comm.size)
        by_dest = np.argsort(dest, kind="stable")
        parts.keep(by_dest)
        self.route = Route(comm, dest[by_dest], grouped=True)
        self.by_dest = by_dest if undoable else None
        del dest
        self.order = np.lexsort((self.received("pid"), self.received("cell")))
        self.lo = comm.exscan(len(self.order)) or 0      # this rank's first row in the file
        self.n = comm.allreduce(len(self.order))

    def received(self, k):
        """Field k of this rank's block of the file, as received (not yet in order)."""
        pt = self.parts
        return self.route.send(self.mesh.cell_gid[pt.cell] if k == "cell" else getattr(pt, k))

    def field(self, k):
        """Field k of this rank's block of the file, in the file's order."""
        a = self.received(k)
        return P.gather_rows(a, self.order, a)

    def undo(self):
        """The particles back in the order they had (undoable=True)."""
        self.parts.keep(np.argsort(self.by_dest))
