"""Field output for ParaView: an XDMF 3 time series over one HDF5 file, written by all ranks.

  fields.h5    /mesh/points (N, d), /mesh/cells (Nc, d + 1)  written once, mesh (file) numbering
               /step_<n>/velocity (N, 3), pressure (N,), vorticity (N,) in 2D, (N, 3) in 3D
  fields.xdmf  a temporal collection of those groups (rewritten after every output)
  particles.h5 / particles.xdmf (output.particles = true): /step_<n>/x (Np, 3), v (Np, 3), id
               as a Polyvertex point cloud per output

Every rank writes its block of every dataset (h5.py), so no rank ever holds the whole mesh.
In 2D velocity has a zero third component because ParaView's vector filters expect three.
Open fields.xdmf in ParaView with the "Xdmf3 Reader" (or "Xdmf3 Reader (Top Level Partition)"),
or read it with meshio.xdmf.TimeSeriesReader.
"""
import os

import h5py
import numpy as np
from petsc4py import PETSc

from . import h5
from .simplex import XDMF_TOPOLOGY
from .io import write_atomic
from .parallel import block, block_rank, exchange, ghost_vec, records, sum_ghosts
from .particle_file import ParticleBlocks


def _node_block(comm, mesh, values):
    """Owned nodal values -> this rank's block of the mesh numbering."""
    n = mesh.n_own_nodes
    r = records(mid=mesh.node_mid[:n], val=values[:n])
    r = exchange(comm, block_rank(r["mid"], mesh.n_nodes, comm.size), r)
    return block(mesh.n_nodes, comm.size, comm.rank)[0], r["val"][np.argsort(r["mid"])]


def cell_vorticity(grad, Vc):
    """Curl of the P1 velocity per cell from its gradients (nc, d + 1, d) and vertex velocities
    Vc (nc, d + 1, d): dv/dx - du/dy (nc, 1) in 2D, the vector (nc, 3) in 3D."""
    if grad.shape[2] == 2:
        return (grad[:, :, 0] * Vc[:, :, 1] - grad[:, :, 1] * Vc[:, :, 0]).sum(axis=1)[:, None]
    return np.cross(grad, Vc).sum(axis=1)


# cells per block of nodal_vorticity: its (cells, d + 1, d) gathers were the largest transient of
# a 3D run's final output (DFG 3D-1Z: +18 MB a rank above the step's peak; blocks: +2)
VORTICITY_CHUNK = 16_384


def nodal_vorticity(mesh, V, chunk=VORTICITY_CHUNK):
    """Vorticity per node (n,) in 2D, (n, 3) in 3D: the volume-weighted mean of the cell values
    around it (summed block by block of `chunk` owned cells, in cell order)."""
    nco = mesh.n_own_cells
    nw, nv = (1 if mesh.dim == 2 else 3), mesh.cells.shape[1]
    acc = ghost_vec(mesh.comm, mesh.n_own_nodes, mesh.n_nodes,
                    mesh.ghost_nodes.astype(PETSc.IntType), nw + 1)
    with acc.localForm() as lf:
        a = lf.getArray().reshape(-1, nw + 1)
        a[:] = 0.0
        for lo in range(0, nco, chunk):
            sl = slice(lo, min(lo + chunk, nco))
            w = cell_vorticity(mesh.grad[sl], V[mesh.cells[sl]])
            idx = mesh.cells[sl].ravel()
            for k in range(nw):
                np.add.at(a[:, k], idx, np.repeat(mesh.area[sl] * w[:, k], nv))
            np.add.at(a[:, nw], idx, np.repeat(mesh.area[sl], nv))
    sum_ghosts(acc)
    with acc.localForm() as lf:
        a = lf.getArray().reshape(-1, nw + 1)
        out = a[:, :nw] / a[:, nw:]
    acc.destroy()
    return out[:, 0] if nw == 1 else out


def _item(path, dims, kind):
    typ, prec = {"f": ("Float", 8), "i": ("Int", 8)}[kind]
    d = " ".join(str(x) for x in dims)
    return (f'<DataItem Dimensions="{d}" DataType="{typ}" Precision="{prec}" Format="HDF">'
            f'{path}</DataItem>')


class FieldSeries:
    """fields.xdmf/fields.h5 (and particles.xdmf/.h5); `restart_step`: keep the outputs up to it
    and drop any later ones, which the restarted run will write again."""

    def __init__(self, comm, out_dir, mesh, particles=False, restart_step=None):
        self.comm, self.mesh, self.particles = comm, mesh, particles
        self.path = os.path.join(out_dir, "fields.h5")
        self.xdmf = os.path.join(out_dir, "fields.xdmf")
        self.ppath = os.path.join(out_dir, "particles.h5")
        self.pxdmf = os.path.join(out_dir, "particles.xdmf")
        self.entries, self.pentries = [], []
        fresh = restart_step is None or not comm.bcast(os.path.isfile(self.path), root=0)
        if fresh:
            self._write_mesh()
        else:
            self.entries = self._truncate(self.path, restart_step)
            if particles and comm.bcast(os.path.isfile(self.ppath), root=0):
                self.pentries = self._truncate(self.ppath, restart_step)
            self._write_xdmf()
        if particles and (fresh or not comm.bcast(os.path.isfile(self.ppath), root=0)):
            h5.Writer(comm, self.ppath).close()

    def _write_mesh(self):
        mesh, comm = self.mesh, self.comm
        lo, pts = _node_block(comm, mesh, mesh.points)
        nco = mesh.n_own_cells
        c = records(gid=mesh.cell_gid[:nco], conn=mesh.node_mid[mesh.cells[:nco]])
        c = exchange(comm, block_rank(c["gid"], mesh.n_cells, comm.size), c)
        clo = block(mesh.n_cells, comm.size, comm.rank)[0]
        w = h5.Writer(comm, self.path)
        try:
            w.block("mesh/points", lo, pts)
            w.block("mesh/cells", clo, c["conn"][np.argsort(c["gid"])].astype(np.int64))
        finally:
            w.close()

    def _truncate(self, path, step):
        """Delete the output groups after `step`; returns [(step, time, count)] of those kept."""
        w = h5.Writer(self.comm, path, mode="a")
        try:
            kept = []
            for g in w.names("/"):
                if not g.startswith("step_"):
                    continue
                n = int(g[5:])
                if n > step:
                    w.delete(g)
                else:
                    kept.append(n)
        finally:
            w.close()
        out = None
        if self.comm.rank == 0:
            with h5py.File(path, "r") as f:
                out = [(n, float(f[f"step_{n:08d}"].attrs["time"]),
                        int(f[f"step_{n:08d}"].attrs.get("count", 0))) for n in sorted(kept)]
        return self.comm.bcast(out, root=0)

    def write(self, s):
        """Append the fields (and particles) of state s; collective."""
        comm, mesh = self.comm, self.mesh
        g = f"step_{s.step:08d}"
        d = mesh.dim
        V3 = np.zeros((len(mesh.points), 3))
        V3[:, :d] = s.V.a
        lo, vb = _node_block(comm, mesh, V3)
        _, pb = _node_block(comm, mesh, s.p.a[:, 0])
        _, wb = _node_block(comm, mesh, nodal_vorticity(mesh, s.V.a))
        w = h5.Writer(comm, self.path, mode="a")
        try:
            if g in w.names("/"):
                w.delete(g)
            w.attrs(g, time=s.t, step=s.step)
            w.block(f"{g}/velocity", lo, vb)
            w.block(f"{g}/pressure", lo, pb)
            w.block(f"{g}/vorticity", lo, wb)
        finally:
            w.close()
        self.entries.append((s.step, s.t, 0))
        if self.particles:
            self.pentries.append((s.step, s.t, self._write_particles(g, s)))
        self._write_xdmf()

    def _write_particles(self, g, s):
        """Group g of the particle series: x, v (3 components) and id in the file's order
        (particle_file); the particles keep their order (the run goes on with the same sums).
        Returns the number of particles."""
        comm, d = self.comm, self.mesh.dim
        blocks = ParticleBlocks(comm, self.mesh, s.parts, undoable=True)
        try:
            w = h5.Writer(comm, self.ppath, mode="a")
            try:
                if g in w.names("/"):
                    w.delete(g)
                w.attrs(g, time=s.t, step=s.step, count=blocks.n)
                for k, name in (("x", "x"), ("v", "v"), ("pid", "id")):
                    a = blocks.field(k)
                    if k != "pid":          # XDMF's vectors have 3 components
                        a3 = np.zeros((len(a), 3))
                        a3[:, :d] = a
                        a = a3
                    w.block(f"{g}/{name}", blocks.lo, a)
                    del a
            finally:
                w.close()
        finally:
            blocks.undo()
        return blocks.n

    def _write_xdmf(self):
        if self.comm.rank != 0:
            return
        N, Nc, d = self.mesh.n_nodes, self.mesh.n_cells, self.mesh.dim
        f = os.path.basename(self.path)
        topo = (f'<Topology TopologyType="{XDMF_TOPOLOGY[d]}" NumberOfElements="{Nc}" '
                f'NodesPerElement="{d + 1}">{_item(f"{f}:/mesh/cells", (Nc, d + 1), "i")}</Topology>\n'
                f'   <Geometry GeometryType="{"XY" if d == 2 else "XYZ"}">'
                f'{_item(f"{f}:/mesh/points", (N, d), "f")}</Geometry>')
        wdims = (N,) if d == 2 else (N, 3)
        grids = [_grid(step, t, topo, [("velocity", f"{f}:/step_{step:08d}/velocity", (N, 3), "f"),
                                       ("pressure", f"{f}:/step_{step:08d}/pressure", (N,), "f"),
                                       ("vorticity", f"{f}:/step_{step:08d}/vorticity", wdims, "f")])
                 for step, t, _ in self.entries]
        write_atomic(self.xdmf, _document("fields", grids))
        if self.particles:
            f = os.path.basename(self.ppath)
            grids = []
            for step, t, n in self.pentries:
                g = f"{f}:/step_{step:08d}"
                topo = (f'<Topology TopologyType="Polyvertex" NumberOfElements="{n}" '
                        f'NodesPerElement="1"/>\n'
                        f'   <Geometry GeometryType="XYZ">{_item(f"{g}/x", (n, 3), "f")}</Geometry>')
                grids.append(_grid(step, t, topo, [("velocity", f"{g}/v", (n, 3), "f"),
                                                   ("id", f"{g}/id", (n,), "i")]))
            write_atomic(self.pxdmf, _document("particles", grids))


def _grid(step, t, topology, attributes):
    """One time of the series: topology and geometry, then nodal attributes (name, path, dims,
    kind); 3-component ones are vectors."""
    out = [f'  <Grid Name="step_{step:08d}" GridType="Uniform">', f'   <Time Value="{t!r}"/>',
           f"   {topology}"]
    for name, path, dims, kind in attributes:
        typ = "Vector" if len(dims) == 2 and dims[1] == 3 else "Scalar"
        out.append(f'   <Attribute Name="{name}" AttributeType="{typ}" Center="Node">'
                   f"{_item(path, dims, kind)}</Attribute>")
    out.append("  </Grid>")
    return "\n".join(out)


def _document(name, grids):
    return ('<?xml version="1.0"?>\n<Xdmf Version="3.0">\n <Domain>\n'
            f'  <Grid Name="{name}" GridType="Collection" CollectionType="Temporal">\n'
            + "\n".join(grids) + "\n  </Grid>\n </Domain>\n</Xdmf>\n")
