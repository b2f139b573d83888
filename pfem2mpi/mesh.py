"""The mesh: gmsh file read on rank 0, METIS partition, per-rank local mesh with one ghost-cell layer.

Numbering.
- The *mesh* numbering (`cell_gid`, `node_mid`) is the order of the gmsh file: it never depends on
  the rank count and is what particles, checkpoints and outputs refer to.
- The *PETSc* numbering of nodes (`node_gid`) is contiguous per rank: rank r owns
  [node_range[0], node_range[1]).  A node is owned by the lowest rank among its cells' owners.
- Local arrays list owned cells first (`n_own_cells`), then ghost cells (every other cell that
  shares a vertex with an owned cell); owned nodes first (`n_own_nodes`), then ghost nodes.
  Within each of these groups, cells and nodes are in the order of a Hilbert curve through
  their positions (`hilbert_key`), and so is the PETSc numbering within a rank: neighbours
  are close in memory, which makes the particle kernels (they walk from cell to cell) about
  1.8 times faster than the file order does (jobs/bench_streamlines.py).
  Every cell touching an owned node is therefore local, so a rank can assemble its own matrix
  rows completely from local cells.
"""
import ctypes
import ctypes.util
import hashlib
import json
import math
import os
import tempfile
from dataclasses import dataclass

import numpy as np

from . import simplex
from .parallel import RunError, on_root, release_freed_memory

# (the names say "edge" for what is a boundary facet: an edge of a triangle, a face of a tetrahedron)
EDGE = simplex.FACES[2]          # edge k of a triangle is the one opposite vertex k
WALL, OPEN = 0, 1                # boundary facet kinds for particles: clamp, or leave (outflow)
EDGE_KIND = np.int8              # their dtype (boundary.BoundaryConditions.edge_kind)
INTERIOR, HALO = -1, -2          # entries of `nbr` that are not a local cell: see Mesh.nbr
LOCAL = np.int32                 # the dtype of the local index arrays: cells, nbr
MAX_BOUNDARIES = 63              # named boundaries: bits of Mesh.node_bnd, values of edge_bnd (int8)


@dataclass
class GlobalMesh:
    points: np.ndarray      # (N, d)
    cells: np.ndarray       # (Nc, d + 1) int64, positively oriented (simplex.py)
    bedges: np.ndarray      # (Ne, d) boundary facets (edges in 2D, triangles in 3D; node ids)
    btag: np.ndarray        # (Ne,) index into names
    names: list             # boundary (physical group) names

    @property
    def dim(self):
        return self.points.shape[1]


@dataclass
class Mesh:
    """Rank-local mesh; see the module docstring for the numbering."""
    comm: object
    points: np.ndarray       # (nl, d) local nodes
    cells: np.ndarray        # (ncl, d + 1) local node indices (LOCAL: int32, as nbr)
    n_own_cells: int
    n_own_nodes: int
    cell_gid: np.ndarray     # (ncl,) mesh cell id
    cell_owner: np.ndarray   # (ncl,) rank owning each local cell
    node_gid: np.ndarray     # (nl,) PETSc node number
    node_mid: np.ndarray     # (nl,) mesh (file) node id
    node_range: tuple
    nbr: np.ndarray          # (ncl, d + 1) neighbour across facet k: local cell, -1 boundary, -2 off-rank
    edge_bnd: np.ndarray     # (ncl, d + 1) boundary index of facet k, -1 if not on the boundary (int8)
    node_bnd: np.ndarray     # (nl,) int64 bit mask of the boundaries a node lies on
    names: list
    n_nodes: int             # global counts
    n_cells: int
    neighbours: np.ndarray   # ranks sharing ghost cells with this one
    fingerprint: str
    # geometry, filled by `geometry()`
    area: np.ndarray = None  # (ncl,) cell measure: area of a triangle, volume of a tetrahedron
    grad: np.ndarray = None  # (ncl, d + 1, d) gradients of the P1 shape functions
    bary: np.ndarray = None  # (ncl, d + 1, d + 1) lambda_k = bary[c,k,0] + sum_a bary[c,k,1+a] x_a
    h: np.ndarray = None     # (ncl,) cell size (d! measure)^(1/d) (simplex.py)
    dm: object = None        # the same partition as a distributed PETSc DMPlex (load_mesh)
    dm_cell: np.ndarray = None  # mesh (file) id of each DMPlex cell

    @property
    def dim(self):
        return self.points.shape[1]

    @property
    def ghost_nodes(self):
        return self.node_gid[self.n_own_nodes:]

    def boundary_nodes(self, name):
        """Local node indices on boundary `name`."""
        bit = np.int64(1) << self.names.index(name)
        return np.flatnonzero(self.node_bnd & bit)


# ----------------------------------------------------------------------------------- reading
def check_mesh_file(path, allow_geo=False):
    """Refuse what gmsh would run as a script: gmsh.open runs a .geo file's commands (SystemCall
    runs shell commands), parses a file of any other unknown kind as .geo, and merges a
    'FILE.opt' beside the file, which is .geo text too.  So only a file named .msh whose first
    line is $MeshFormat is read as data (read_gmsh opens it through a link in a private folder,
    with no .opt beside it); a .geo only with allow_geo (the command line's --allow-geo: the
    person running decides, not the case file)."""
    if not os.path.isfile(path):
        raise RunError(f"mesh file {path!r} does not exist")
    if path.endswith(".geo"):
        if allow_geo:
            return
        raise RunError(f"mesh file {path!r} is a gmsh script (.geo), which can run shell "
                       f"commands (SystemCall): mesh it with gmsh first (gmsh -2 {path} -o "
                       "MESH.msh, -3 in 3D) and give the .msh, or run with --allow-geo if you "
                       "trust it")
    try:
        with open(path, "rb") as f:
            first = f.readline(64)
    except OSError as e:
        raise RunError(f"mesh file {path!r} cannot be read: {e.strerror or e}") from None
    if not path.endswith(".msh") or not first.startswith(b"$MeshFormat"):   # (gmsh's own test)
        raise RunError(f"mesh file {path!r} is not a gmsh .msh file (expected a name ending in "
                       f".msh whose first line is $MeshFormat; the first line is {first[:30]!r})")


def read_gmsh(path, size_factor=1.0, max_cells=None, allow_geo=False):
    """Read a gmsh .msh (2.2 or 4.1) file with the gmsh API, or, with allow_geo, a .geo file,
    meshed here and refused if it would have more than max_cells triangles (check_mesh_file);
    returns a GlobalMesh."""
    check_mesh_file(path, allow_geo)
    if not path.endswith(".msh"):
        return _read_gmsh(path, path, size_factor, max_cells)
    private = None
    try:
        private = tempfile.TemporaryDirectory(prefix="pfem2mpi-mesh-")
        link = os.path.join(private.name, "mesh.msh")     # (gmsh would merge PATH.opt, not this)
        os.symlink(os.path.abspath(path), link)
    except OSError:                  # no symbolic links here: refuse a FILE.opt instead
        if private is not None:
            private.cleanup()
        if os.path.exists(path + ".opt"):
            raise RunError(f"mesh file {path!r} has a {os.path.basename(path)}.opt beside it, "
                           "which gmsh would run as a script: remove or rename it") from None
        return _read_gmsh(path, path, size_factor, max_cells)
    with private:
        return _read_gmsh(link, path, size_factor, max_cells)


def _read_gmsh(path, shown, size_factor, max_cells):
    import gmsh

    from .geometry import _gmsh_initialized

    own = not _gmsh_initialized()
    if own:
        gmsh.initialize(readConfigFiles=False)
    try:
        # fatal errors only, but printed: a fatal gmsh error exits the process, and with the
        # terminal off it would do so without a word; plain errors come back as exceptions,
        # which the message below names with the user's file (gmsh's own line named the
        # private link)
        gmsh.option.setNumber("General.Terminal", 1)
        gmsh.option.setNumber("General.Verbosity", 0)
        gmsh.clear()
        try:
            gmsh.open(path)
        except Exception as e:
            raise RunError(f"mesh file {shown!r} cannot be read by gmsh: "
                           f"{str(e).replace(path, shown)}") from None
        if path.endswith(".geo"):
            from .geometry import TooLarge, generate_mesh
            try:
                generate_mesh(max_cells, f"mesh.file = {shown!r}", size_factor)
            except TooLarge as e:
                raise RunError(str(e)) from None
        tags, coords, _ = gmsh.model.mesh.getNodes()
        if len(tags) == 0:
            raise RunError(f"mesh file {shown!r} holds no nodes")
        index = np.full(int(tags.max()) + 1, -1, dtype=np.int64)
        index[tags.astype(np.int64)] = np.arange(len(tags))
        # the dimension is the file's: tetrahedra make it 3D, else triangles 2D
        d = 3 if len(gmsh.model.mesh.getElements(dim=3)[0]) else 2
        xyz = coords.reshape(-1, 3)[:, :d]
        cell_name, facet_name = simplex.CELL_NAME[d], simplex.FACET_NAME[d]

        blocks = []
        for etype, _, enodes in zip(*gmsh.model.mesh.getElements(dim=d)):
            if etype != simplex.GMSH_CELL[d]:
                kind = gmsh.model.mesh.getElementProperties(etype)[0]
                raise RunError(f"mesh {shown!r}: only {d + 1}-node {cell_name}s are supported, found "
                               f"{kind} elements (gmsh element type {etype})")
            blocks.append(enodes.reshape(-1, d + 1))
        if not blocks:
            raise RunError(f"mesh {shown!r} holds no triangles or tetrahedra")
        cells = index[np.concatenate(blocks).astype(np.int64)]
        if max_cells is not None and len(cells) > max_cells:
            raise RunError(f"mesh {shown!r} has {len(cells)} {cell_name}s, more than mesh.max_cells = "
                           f"{max_cells} (raise mesh.max_cells to run it)")

        group = "curve" if d == 2 else "surface"
        names, bedges, btag = [], [], []
        for dim, ptag in gmsh.model.getPhysicalGroups(dim=d - 1):
            name = gmsh.model.getPhysicalName(dim, ptag)
            if not name:
                raise RunError(f"mesh {shown!r}: physical {group} group {ptag} has no name; "
                               "name every boundary group in gmsh")
            if name not in names:
                names.append(name)
            for ent in gmsh.model.getEntitiesForPhysicalGroup(dim, ptag):
                for etype, _, enodes in zip(*gmsh.model.mesh.getElements(dim=d - 1, tag=ent)):
                    if etype != simplex.GMSH_FACET[d]:
                        raise RunError(f"mesh {shown!r}: boundary elements must be {d}-node "
                                       f"{'lines' if d == 2 else 'triangles'}")
                    e = index[enodes.astype(np.int64)].reshape(-1, d)
                    bedges.append(e)
                    btag.append(np.full(len(e), names.index(name)))
        if not names:
            raise RunError(f"mesh {shown!r} has no named physical {group} groups: the boundaries "
                           "must be named physical groups")
        if len(names) > MAX_BOUNDARIES:
            raise RunError(f"mesh {shown!r} names {len(names)} physical {group} groups; at most "
                           f"{MAX_BOUNDARIES} boundaries are supported (merge groups that share "
                           "a boundary condition)")
    finally:
        if own:
            gmsh.finalize()

    # keep only the nodes that cells use
    used = np.unique(cells)
    renum = np.full(len(xyz), -1, dtype=np.int64)
    renum[used] = np.arange(len(used))
    bedges = renum[np.concatenate(bedges)]
    if (bedges < 0).any():
        raise RunError(f"mesh {shown!r}: boundary {facet_name}s use nodes that no {cell_name} uses")
    return orient(GlobalMesh(xyz[used].copy(), renum[cells], bedges, np.concatenate(btag), names), shown)


def orient(gm, where="mesh"):
    """Make every cell positively oriented (simplex.py); reject degenerate ones."""
    d = gm.dim
    vol = simplex.signed_measure(gm.points[gm.cells])
    scale = np.ptp(gm.points, axis=0).max() ** d
    bad = np.abs(math.factorial(d) * vol) <= 1e-14 * scale
    if bad.any():
        c = int(np.flatnonzero(bad)[0])
        raise RunError(f"{where}: {bad.sum()} degenerate (zero-{'area' if d == 2 else 'volume'}) "
                       f"{simplex.CELL_NAME[d]}(s), first is cell {c} (0-based, in file order) at "
                       f"{gm.points[gm.cells[c]].round(6).tolist()}")
    neg = vol < 0
    gm.cells[neg] = gm.cells[neg][:, [0, 2, 1] + list(range(3, d + 1))]
    check_folds(gm, where)
    return gm


# Facet pairs per block in check_folds: all at once, their coordinates and edge vectors took
# about 250 MB on rank 0 for 267k tetrahedra (more than the rest of the serial read).
FOLD_CHUNK = 65_536


def check_folds(gm, where="mesh"):
    """Reject inverted (folded) cells: once every cell is positively oriented, the two cells
    sharing a facet must lie on opposite sides of it, i.e. cell c with its vertex k (opposite
    the shared facet k) replaced by the other cell's far vertex must be negatively oriented.
    (A negatively oriented cell alone is only a vertex ordering, which orient() fixes; an
    overlap is a broken mesh.)"""
    d = gm.dim
    nbr, _ = neighbours(gm.cells, len(gm.points))
    c_all, k_all = np.nonzero(nbr >= 0)
    bad_pairs, first = [], None
    for lo in range(0, len(c_all), FOLD_CHUNK):
        c, k = c_all[lo:lo + FOLD_CHUNK], k_all[lo:lo + FOLD_CHUNK]
        o = nbr[c, k]
        face = gm.cells[c[:, None], simplex.FACES[d][k]]              # (m, d) the shared facet
        other = gm.cells[o].sum(axis=1) - face.sum(axis=1)             # o's vertex off the facet
        p = gm.points[gm.cells[c]]
        p[np.arange(len(c)), k] = gm.points[other]
        bad = simplex.signed_measure(p) >= 0
        if bad.any():
            bad_pairs += [c[bad], o[bad]]
            if first is None:
                i = int(np.flatnonzero(bad)[0])
                first = int(c[i]), int(o[i]), face[i]
    if first is not None:
        cells = sorted({int(x) for x in np.concatenate(bad_pairs)})
        ci, oi, fi = first
        name = simplex.CELL_NAME[d]
        raise RunError(f"{where}: {len(cells)} inverted (folded) {name}(s): cells {ci} and "
                       f"{oi} (0-based, in file order) overlap across the "
                       f"{simplex.FACET_NAME[d]} between nodes {fi.tolist()} "
                       f"near {gm.points[fi].mean(axis=0).round(6).tolist()}")


def mesh_source(case, cache_dir=None):
    """Path of the .msh/.geo file for a case, generating (and caching) it with gmsh if asked."""
    m = case["mesh"]
    if m["file"] is not None:
        return m["file"]
    from . import geometry

    if m["generator"] not in geometry.GENERATORS:
        raise RunError(f"mesh.generator = {m['generator']!r} is unknown; "
                       f"known: {sorted(geometry.GENERATORS)}")
    key = hashlib.sha1(json.dumps([m["generator"], m["params"]], sort_keys=True).encode()).hexdigest()[:12]
    cache_dir = cache_dir or os.environ.get("PFEM2MPI_CACHE",
                                            os.path.join(os.path.expanduser("~"), ".cache", "pfem2mpi"))
    os.makedirs(cache_dir, exist_ok=True)
    path = os.path.join(cache_dir, f"{m['generator']}-{key}.msh")
    if not os.path.isfile(path):
        try:
            geometry.generate(m["generator"], dict(m["params"]), path, m["max_cells"])
        except ValueError as e:      # unknown or bad parameters, or too large a mesh
            raise RunError(f"{case.get('source', 'the case')}: {e}") from None
    return path


# ------------------------------------------------------------------------------ connectivity
def _sorted_rows(rows):
    """Order of the rows of an int array (n, d) lexicographically, and where row i == row i+1."""
    order = np.lexsort(rows.T[::-1])
    r = rows[order]
    same = (r[1:] == r[:-1]).all(axis=1)
    return order, same


def neighbours(cells, n_nodes):
    """nbr[c, k] = cell across facet k (opposite vertex k), -1 on the boundary; and the sorted
    vertices of every facet (nc, d + 1, d)."""
    nc, d = len(cells), cells.shape[1] - 1
    faces = np.sort(cells[:, simplex.FACES[d]], axis=2)            # (nc, d + 1, d)
    order, same = _sorted_rows(faces.reshape(-1, d))
    nbr = np.full((d + 1) * nc, INTERIOR, dtype=np.int64)
    same = np.flatnonzero(same)
    if len(same) and (np.diff(same) == 1).any():
        raise RunError(f"mesh is not manifold: a {simplex.FACET_NAME[d]} is shared by more than "
                       f"two {simplex.CELL_NAME[d]}s")
    a, b = order[same], order[same + 1]
    nbr[a] = b // (d + 1)
    nbr[b] = a // (d + 1)
    return nbr.reshape(nc, d + 1), faces


def boundary_map(gm, nbr, faces):
    """edge_bnd[c, k] = boundary index of the boundary facet k of cell c (-1 if interior)."""
    d = gm.dim
    edge_bnd = np.full(nbr.shape, -1, dtype=np.int64)
    open_ = np.flatnonzero(nbr.ravel() == INTERIOR)
    # sort the open facets and the named boundary facets together: a named facet is followed
    # by the open facet with the same vertices (ties: the named ones, listed first, come first)
    rows = np.concatenate([np.sort(gm.bedges, axis=1), faces.reshape(-1, d)[open_]])
    named = np.arange(len(rows)) < len(gm.bedges)
    order = np.lexsort(np.vstack([~named, rows.T[::-1]]))
    r = rows[order]
    match = (r[1:] == r[:-1]).all(axis=1) & named[order[:-1]] & ~named[order[1:]]
    hit_open = order[1:][match] - len(gm.bedges)
    hit = np.zeros(len(open_), dtype=bool)
    hit[hit_open] = True
    if not hit.all():
        c = open_[~hit][0] // (d + 1)
        raise RunError(f"mesh: {int((~hit).sum())} boundary {simplex.FACET_NAME[d]}(s) belong to no "
                       f"named physical group (first in cell {c}, near "
                       f"{gm.points[gm.cells[c]].mean(0).round(4).tolist()})")
    edge_bnd.ravel()[open_[hit_open]] = gm.btag[order[:-1][match]]
    return edge_bnd


# ---------------------------------------------------------------------------------- partition
# METIS's balance tolerance for a restart's partition on its checkpoint's particles (cell_work):
# offline on the 52k / 72k DFG checkpoints, 2% left cells, particles and sub-steps 3.4 / 4.1 / 1.9%
# and 4.4 / 4.6 / 3.6% apart, 0.5% 0.7 / 0.2 / 1.0% and 0.4 / 1.0 / 0.3%
RESTART_TOLERANCE = 0.005


def checkpoint_flow(path, n_nodes, n_cells, chunk=1 << 22):
    """The nodal velocity (N, d) and the particles per mesh cell (Nc,) of a checkpoint, for
    cell_work; (None, None) for a file that is not one of this mesh's (checkpoint.check_mesh
    reports it).  The particle cells are counted 4M at a time."""
    import h5py
    try:
        with h5py.File(path, "r") as f:
            velocity = f["nodes/velocity"][...]
            cells = f["particles/cell"]
            if (len(velocity) != n_nodes or not np.issubdtype(cells.dtype, np.integer)
                    or not np.isfinite(velocity).all()):       # (checkpoint.read reports it)
                return None, None
            counts = np.zeros(n_cells, dtype=np.int64)
            for lo in range(0, len(cells), chunk):
                c = cells[lo:lo + chunk]
                if len(c) and (c.min() < 0 or c.max() >= n_cells):
                    return None, None
                counts += np.bincount(c, minlength=n_cells)
    except (OSError, KeyError, ValueError):
        return None, None
    return velocity, counts


def cell_work(gm, case, velocity=None, counts=None):
    """Expected cost of each cell in a step, as balance constraints: without `counts`, two
    (Nc, 2): the FEM stages and the per-particle work (1 per cell: about the same in every
    cell), and the streamline sub-steps of its particles, U dt / (substep_courant h); with the
    particles per cell `counts` (a restart's checkpoint), three (Nc, 3): the FEM stages (1),
    the per-particle stages (counts) and the sub-steps (counts U dt / (substep_courant h)).
    U is the cell's speed in `velocity` (nodal, (N, d): a restart passes its checkpoint's V^n),
    or else the largest initial or boundary speed everywhere.  The stages are separated by
    exchanges, so each one must be balanced by itself: a single mixed weight left one rank with
    35% more sub-steps and the other waiting.  The particles per cell are far from uniform in a
    developed flow: DFG 2D-2 on 72k triangles at t = 10, partitioned on [1, sub-steps], gave
    one rank 4% more cells, 13% more particles and 6.5% more sub-steps (6.4% measured); on
    [1, counts, counts x sub-steps] within 4.6% of each other in all three (README: Migration
    waiting, measured).  The uniform estimate is good on DFG 2D-2 (56% of the sub-steps predicted on
    the cylinder's rank, 57% measured); on the Re 1000 case both estimates predict a balance
    and 54% are measured on the downstream rank (particles that cross the cut finish their
    sub-steps there), and the velocity-weighted partition is within 0.01% of the uniform one.
    The velocity weighting is for flows whose developed state is far from the initial one;
    no measured case here gains from it yet."""
    from .expr import evaluate_at
    d = gm.dim
    m = np.abs(math.factorial(d) * simplex.signed_measure(gm.points[gm.cells]))
    h = np.sqrt(m) if d == 2 else m ** (1.0 / d)
    pc = case["particles"]
    if velocity is not None and len(velocity) == len(gm.points):
        U = np.linalg.norm(np.asarray(velocity)[gm.cells], axis=2).mean(axis=1)
    else:
        speeds = [0.0]
        for e in list(case["initial"]["velocity"]) + [c for bc in case["boundary"].values()
                                                      for c in bc.get("velocity", [])]:
            v = np.abs(evaluate_at(e, gm.points, 0.0))      # (a boundary formula off its boundary
            speeds.append(float(v[np.isfinite(v)].max(initial=0.0)))   # may be inf: skipped)
        U = max(speeds) or case["forces"]["reference_velocity"]
    nsub = np.clip(np.ceil(U * case["time"]["dt"] / (pc["substep_courant"] * h)), 1,
                   pc["max_substeps"])
    if counts is None:
        return np.stack([np.ones(len(h)), nsub], axis=1).astype(np.int64)
    counts = np.asarray(counts, dtype=np.int64)
    return np.stack([np.ones(len(h), dtype=np.int64), counts, counts * nsub.astype(np.int64)],
                    axis=1)


def metis_partition(cells, n_nodes, nparts, weights=None, tolerance=0.02):
    """Cell partition by METIS (Debian's libmetis5, 32-bit indices) of the cells' dual graph
    (neighbours across an edge), balancing the cell count, or every column of `weights`
    ((Nc,) or (Nc, ncon): METIS's multi-constraint k-way partition), each part at most
    `tolerance` above the mean of each."""
    if nparts == 1:
        return np.zeros(len(cells), dtype=np.int64)
    name = ctypes.util.find_library("metis") or "libmetis.so.5"
    lib = ctypes.CDLL(name)
    idx = ctypes.c_int32
    P = ctypes.POINTER(idx)
    nbr, _ = neighbours(np.asarray(cells, dtype=np.int64), n_nodes)
    ok = nbr >= 0
    xadj = np.concatenate([[0], np.cumsum(ok.sum(axis=1))]).astype(np.int32)
    adjncy = np.ascontiguousarray(nbr[ok], dtype=np.int32)
    w = np.ones((len(cells), 1)) if weights is None else np.asarray(weights).reshape(len(cells), -1)
    w = np.maximum(w, 1).astype(np.int64)
    # METIS sums each constraint in 32 bits: scale a column whose sum would pass 2^30 (particles x
    # sub-steps on a 5M-cell mesh can reach 3e9)
    scale = np.maximum(-(-w.sum(axis=0) // 2 ** 30), 1)
    vwgt = np.ascontiguousarray(np.maximum(-(-w // scale), 1), dtype=np.int32)
    ncon = vwgt.shape[1]
    opts = np.zeros(40, dtype=np.int32)
    lib.METIS_SetDefaultOptions(opts.ctypes.data_as(P))
    part = np.zeros(len(cells), dtype=np.int32)
    objval = idx(0)
    ubvec = np.full(ncon, 1.0 + tolerance, dtype=np.float32)
    status = lib.METIS_PartGraphKway(
        ctypes.byref(idx(len(cells))), ctypes.byref(idx(ncon)), xadj.ctypes.data_as(P),
        adjncy.ctypes.data_as(P), vwgt.ctypes.data_as(P), None, None,
        ctypes.byref(idx(nparts)), None, ubvec.ctypes.data_as(ctypes.POINTER(ctypes.c_float)),
        opts.ctypes.data_as(P), ctypes.byref(objval), part.ctypes.data_as(P))
    if status != 1:
        raise RunError(f"METIS_PartGraphKway failed with status {status}")
    part = part.astype(np.int64)
    if len(np.unique(part)) != nparts:
        raise RunError(f"METIS gave {len(np.unique(part))} non-empty parts for {nparts} ranks: "
                       "the mesh is too small for this many ranks")
    return part


def fingerprint(gm):
    h = hashlib.sha1()
    h.update(np.ascontiguousarray(gm.cells, dtype=np.int64).tobytes())
    h.update(np.round(gm.points, 12).tobytes())
    h.update(json.dumps(gm.names).encode())
    return h.hexdigest()[:16]


def hilbert_key(xy, bits=16):
    """Position of each point along a Hilbert curve through the bounding square (cube) of `xy`
    (n, d), on a 2^bits grid per axis: points close on the curve are close in space."""
    lo = xy.min(axis=0)
    span = max(float((xy.max(axis=0) - lo).max()), 1e-300) * (1 + 1e-9)
    n = 1 << bits
    X = [np.minimum(((xy[:, a] - lo[a]) / span * n).astype(np.int64), n - 1)
         for a in range(xy.shape[1])]
    return _hilbert_2d(X[0], X[1], n) if len(X) == 2 else _hilbert_nd(X, bits)


def _hilbert_2d(x, y, n):
    """The planar curve by quadrant rotation (the classic xy -> d)."""
    key = np.zeros(len(x), dtype=np.int64)
    s = n >> 1
    while s > 0:
        rx = (x & s) > 0
        ry = (y & s) > 0
        key += s * s * ((3 * rx) ^ ry)
        # rotate the quadrant so that the curve inside it starts and ends at the right corners
        flip = ~ry & rx
        x = np.where(flip, s - 1 - x, x)
        y = np.where(flip, s - 1 - y, y)
        x, y = np.where(ry, x, y), np.where(ry, y, x)
        s >>= 1
    return key


def _hilbert_nd(X, bits):
    """The curve in d dimensions (Skilling 2004, "Programming the Hilbert curve": axes to the
    transposed index, then its bits interleaved); d * bits <= 62."""
    X = [x.copy() for x in X]
    d = len(X)
    Q = 1 << (bits - 1)
    while Q > 1:                                   # inverse undo of the excess work
        P = Q - 1
        for i in range(d):
            hi = (X[i] & Q) > 0
            t = np.where(hi, 0, (X[0] ^ X[i]) & P)
            X[0] = np.where(hi, X[0] ^ P, X[0] ^ t)
            if i:
                X[i] = X[i] ^ t
        Q >>= 1
    for i in range(1, d):                          # Gray encode
        X[i] ^= X[i - 1]
    t = np.zeros_like(X[0])
    Q = 1 << (bits - 1)
    while Q > 1:
        t = np.where((X[d - 1] & Q) > 0, t ^ (Q - 1), t)
        Q >>= 1
    key = np.zeros_like(X[0])
    for b in range(bits - 1, -1, -1):
        for i in range(d):
            key = (key << 1) | (((X[i] ^ t) >> b) & 1)
    return key


def split(gm, nparts, part=None):
    """On rank 0: the local-mesh dictionaries of every rank (cell partition `part`, METIS's by
    default)."""
    N, Nc, nv = len(gm.points), len(gm.cells), gm.cells.shape[1]
    nbr_g, faces = neighbours(gm.cells, N)
    edge_bnd_g = boundary_map(gm, nbr_g, faces)
    if part is None:
        part = metis_partition(gm.cells, N, nparts)

    node_owner = np.full(N, nparts, dtype=np.int64)
    np.minimum.at(node_owner, gm.cells.ravel(), np.repeat(part, nv))
    # locality: cells and nodes of a rank in Hilbert order (ties: file order)
    nkey = hilbert_key(gm.points)
    ckey = hilbert_key(gm.points[gm.cells].mean(axis=1))
    order = np.lexsort((np.arange(N), nkey, node_owner))
    gid = np.empty(N, dtype=np.int64)
    gid[order] = np.arange(N)
    counts = np.bincount(node_owner, minlength=nparts)
    starts = np.concatenate([[0], np.cumsum(counts)])

    node_bnd = np.zeros(N, dtype=np.int64)
    for b in range(len(gm.names)):
        nodes = np.unique(gm.bedges[gm.btag == b])
        node_bnd[nodes] |= np.int64(1) << b
    fp = fingerprint(gm)

    out = []
    for r in range(nparts):
        own = np.flatnonzero(part == r)
        own = own[np.argsort(ckey[own], kind="stable")]
        touch = np.zeros(N, dtype=bool)
        touch[gm.cells[own]] = True
        ghost = np.flatnonzero(touch[gm.cells].any(axis=1) & (part != r))
        ghost = ghost[np.argsort(ckey[ghost], kind="stable")]
        lc = np.concatenate([own, ghost])
        nodes = np.unique(gm.cells[lc])
        mine = node_owner[nodes] == r
        onodes, gnodes = nodes[mine], nodes[~mine]
        lnodes = np.concatenate([onodes[np.argsort(gid[onodes])], gnodes[np.argsort(gid[gnodes])]])
        lidx = np.full(N, -1, dtype=np.int64)
        lidx[lnodes] = np.arange(len(lnodes))
        cidx = np.full(Nc, -1, dtype=np.int64)
        cidx[lc] = np.arange(len(lc))
        nb = nbr_g[lc]
        lnb = np.where(nb >= 0, cidx[np.maximum(nb, 0)], INTERIOR)
        lnb = np.where((nb >= 0) & (lnb < 0), HALO, lnb)
        # the local index arrays in 32 bits (a rank's cells and nodes stay far below 2^31)
        out.append(dict(points=gm.points[lnodes], cells=lidx[gm.cells[lc]].astype(LOCAL),
                        n_own_cells=len(own),
                        n_own_nodes=len(onodes), cell_gid=lc, cell_owner=part[lc],
                        node_gid=gid[lnodes], node_mid=lnodes,
                        node_range=(int(starts[r]), int(starts[r + 1])), nbr=lnb.astype(LOCAL),
                        edge_bnd=edge_bnd_g[lc].astype(np.int8), node_bnd=node_bnd[lnodes],
                        names=list(gm.names),
                        n_nodes=N, n_cells=Nc, neighbours=np.setdiff1d(np.unique(part[ghost]), [r]),
                        fingerprint=fp))
    return out


def geometry(m):
    """Measures, shape-function gradients, barycentric maps and sizes of the local cells."""
    m.area, m.bary, m.grad, m.h = simplex.cell_geometry(m.points, m.cells)
    return m


def to_dmplex(comm, gm, part, dim):
    """The mesh as a distributed PETSc DMPlex: built on rank 0 (gm, part given there, None
    elsewhere), handed the METIS partition through a shell partitioner and distributed with a
    one-cell overlap.  Returns (dm, mesh_cell): mesh_cell[c] is the mesh (file) id of the
    DMPlex's local cell c."""
    from mpi4py import MPI
    from petsc4py import PETSc

    if comm.rank == 0:
        cells = gm.cells.astype(PETSc.IntType)
        pts = gm.points
        order = np.argsort(part, kind="stable").astype(PETSc.IntType)
        sizes = np.bincount(part, minlength=comm.size).astype(PETSc.IntType)
    else:
        cells, pts = np.zeros((0, dim + 1), dtype=PETSc.IntType), np.zeros((0, dim))
        order, sizes = np.zeros(0, dtype=PETSc.IntType), np.zeros(comm.size, dtype=PETSc.IntType)
    # built without faces and edges, which each rank adds to its own part after the
    # distribution: interpolated on rank 0, the whole mesh's took 156 MB there for 267k
    # tetrahedra (the ranks' peaks 539 / 360 MB)
    dm = PETSc.DMPlex().createFromCellList(dim, cells, pts, interpolate=False, comm=comm)
    partitioner = dm.getPartitioner()
    partitioner.setType(PETSc.Partitioner.Type.SHELL)
    partitioner.setShellPartition(comm.size, sizes, order)
    # on rank 0 the cells are DMPlex points 0 .. Nc-1 in mesh order: send each point's number
    # along the migration star forest to learn the mesh id of every distributed cell
    orig = np.arange(dm.getChart()[1], dtype=PETSc.IntType)
    if comm.size > 1:
        sf = dm.distribute(overlap=1)
        new = np.full(dm.getChart()[1], -1, dtype=PETSc.IntType)
        sf.bcastBegin(MPI.INT if PETSc.IntType == np.int32 else MPI.INT64_T, orig, new, MPI.REPLACE)
        sf.bcastEnd(MPI.INT if PETSc.IntType == np.int32 else MPI.INT64_T, orig, new, MPI.REPLACE)
        orig = new
    cs, ce = dm.getHeightStratum(0)
    mesh_cell = orig[cs:ce].astype(np.int64)
    dm = dm.interpolate() or dm     # (cells stay the points 0 .. Nc-1 of height 0)
    dm.setName("mesh")
    return dm, mesh_cell


def dmplex_cells(dm, mesh_cell):
    """(owned, overlap) mesh cell ids of this rank's part of the DMPlex."""
    cs, ce = dm.getHeightStratum(0)
    ghost = np.zeros(ce - cs, dtype=bool)
    if dm.getComm().getSize() > 1:
        ghost = np.isin(np.arange(cs, ce), dm.getPointSF().getGraph()[1])
    return np.sort(mesh_cell[~ghost]), np.sort(mesh_cell[ghost])


def load_mesh(comm, case, with_dmplex=True, velocity_from=None, keep_dmplex=False, allow_geo=False):
    """Read (or generate) the case's mesh on rank 0, partition it with METIS, give each rank its
    Mesh, and hand the same partition to a distributed DMPlex, checked against the solver's
    owned and ghost cells.  The solver works on the plain arrays, so the DMPlex (about 4 KB per
    owned node in 3D, interpolated with its overlap) is freed after the check unless
    `keep_dmplex` (then `mesh.dm`, `mesh.dm_cell`).  `velocity_from`: a checkpoint whose nodal
    velocity weights the partition (cell_work)."""
    from .parallel import check_all

    def build():
        from .boundary import check_names
        path = mesh_source(case)
        gm = read_gmsh(path, case["mesh"]["size_factor"], case["mesh"]["max_cells"], allow_geo)
        check_names(gm.names, case, path)
        from .config import check_dimension
        check_dimension(case, gm.dim, repr(path))
        velocity = counts = None
        if velocity_from is not None and comm.size > 1:
            velocity, counts = checkpoint_flow(velocity_from, len(gm.points), len(gm.cells))
        # a restart's measured particles make the estimate worth a tight balance: 0.5% (the
        # uniform estimate of a fresh start, 2%)
        part = metis_partition(gm.cells, len(gm.points), comm.size,
                               cell_work(gm, case, velocity, counts),
                               tolerance=0.02 if counts is None else RESTART_TOLERANCE)
        basis = "estimate" if counts is None else "checkpoint"
        return gm, part, split(gm, comm.size, part), basis

    gm, part, parts, basis = on_root(comm, build) or (None, None, None, None)
    local = comm.scatter(parts, root=0)
    # what the partition's weights came from (summary.json load_balance.partition): "estimate"
    # (cell_work's uniform estimate: a fresh start, 1 rank, checkpoint.rebalance = false) or
    # "checkpoint" (the checkpoint's particles and flow)
    basis = comm.bcast(basis)
    mesh = geometry(Mesh(comm=comm, **local))
    mesh.partition_basis = basis
    if with_dmplex:
        mesh.dm, mesh.dm_cell = to_dmplex(comm, gm, part, mesh.dim)
        owned, overlap = dmplex_cells(mesh.dm, mesh.dm_cell)
        same = (np.array_equal(owned, np.sort(mesh.cell_gid[:mesh.n_own_cells])) and
                np.array_equal(overlap, np.sort(mesh.cell_gid[mesh.n_own_cells:])))
        check_all(comm, same, f"rank {comm.rank}: the DMPlex partition or overlap differs from the "
                              "solver's local mesh")
        if not keep_dmplex:
            mesh.dm.destroy()
            mesh.dm = mesh.dm_cell = None
    del gm, part, parts
    release_freed_memory()       # the global mesh and its checks (rank 0), the parts, the DMPlex
    return mesh
