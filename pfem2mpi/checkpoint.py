"""HDF5 checkpoints that restart a run exactly, on any number of ranks.

A checkpoint holds everything the next step needs, in the mesh (file) numbering, so that it does
not depend on the rank count that wrote it:

  /nodes/velocity (N, d), /nodes/pressure (N,)          V^n, p^n
  /nodes/velocity_prev, /nodes/acceleration_prev (N, d) V^{n-1}, a^{n-1} (streamline extrapolation)
  /nodes/pressure_gradient_prev (N, d)                 M_L^-1 G p^{n-1} (halves_extrapolation;
                                                        absent in files written before it)
  /particles/x, v (Np, d), pid, cell (Np,)              sorted by (mesh cell, id)
  /history/forces_<boundary> (steps, 6), /history/steps (steps, 5)
                                                        the rows of the CSV files so far
  attributes: format, version, step, time, dt, the particle balance, solver counters, the
              mesh fingerprint and sizes, the resolved case (JSON and TOML), the writer's rank count

Atomic: every rank writes to `<name>.h5.tmp` (its own blocks, see h5.py), and rank 0 renames it
to `<name>.h5` once the file is closed, so a file with a final name is always complete; a crash
mid-write leaves only a `.tmp` that is never read.  The newest `keep` are kept; `latest` is the
complete checkpoint with the highest step.
"""
import glob
import json
import os
import re
import time

import numpy as np

from . import h5
from . import particles as P
from .config import REQUIRED, SCHEMA, CaseError, to_toml
from .parallel import Route, block, block_rank, check_all, exchange, fetch, on_root, records
from .particle_file import ParticleBlocks

FORMAT, VERSION = "pfem2mpi-checkpoint", 1
# the nodal datasets and the fields of write's node records they hold
NODE_DATA = {"nodes/velocity": "V", "nodes/pressure": "p", "nodes/velocity_prev": "Vp",
             "nodes/acceleration_prev": "Ap", "nodes/pressure_gradient_prev": "Gp"}
# datasets a checkpoint written before them lacks (read as absent: attribute has_<key> false)
OPTIONAL_NODE_DATA = {"nodes/pressure_gradient_prev"}
NAME = re.compile(r"ckpt_(\d+)\.h5$")
# what a restart may change; every other key of the case must equal the checkpoint's
MAY_CHANGE = {"name", "source", "mesh.max_cells", "initial.velocity", "initial.pressure",
              "time.end", "time.max_steps", "time.dt", "time.max_cfl",
              "forces.average_from", "forces.smooth_time",
              # the linear solvers of the same constant systems (less memory after a restart:
              # solver.factorise = "never"); the results move by the solvers' tolerance
              "solver.factorise", "solver.petsc_options"}
MAY_CHANGE_SECTIONS = {"output", "checkpoint", "reference"}
# and the value of each boundary (its velocity or pressure expressions), so that a run stopped
# by a value that turned non-finite goes on from its last good step with the expression
# mended; the boundaries' names and kinds (velocity or pressure) may not change
# keys added with a new default behaviour: a checkpoint written before them ran with this one
ABSENT_MEANS = {"solver.viscous": "path", "solver.boundary_acceleration": "time_derivative",
                "solver.viscous_time": "first_order", "solver.halves_extrapolation": 0.0}


class CheckpointError(CaseError):
    """A checkpoint that cannot be used: missing, truncated, foreign, or from another mesh/case."""


def directory(out_dir):
    return os.path.join(out_dir, "checkpoints")


def complete(out_dir):
    """[(step, path)] of the complete checkpoints in out_dir, oldest first."""
    found = []
    for p in glob.glob(os.path.join(directory(out_dir), "ckpt_*.h5")):
        m = NAME.search(p)
        if m:
            found.append((int(m.group(1)), p))
    return sorted(found)


def resolve(spec, out_dir):
    """The checkpoint file named by --restart: a path, or 'latest' in out_dir."""
    if spec == "latest":
        found = complete(out_dir)
        if not found:
            raise CheckpointError(f"--restart latest: no complete checkpoint in {directory(out_dir)}")
        return found[-1][1]
    if os.path.isdir(spec):
        found = complete(spec) or complete(os.path.dirname(os.path.abspath(spec)))
        if not found:
            raise CheckpointError(f"--restart {spec}: no complete checkpoint in that directory")
        return found[-1][1]
    if not os.path.isfile(spec):
        raise CheckpointError(f"checkpoint {spec!r} does not exist")
    return spec


def belongs_to(path, out_dir):
    """Is checkpoint `path` one of out_dir's?"""
    d = directory(out_dir)
    return os.path.isdir(d) and os.path.samefile(os.path.dirname(os.path.abspath(path)), d)


# ----------------------------------------------------------------------------- writing
def write(comm, out_dir, mesh, solver, s, case, logs, keep, hook=None):
    """Write the checkpoint of state s (collective); returns (path, seconds).  s.parts ends
    sorted by cell and id, the order a restarted run gives its particles, so that both runs go
    on with the same sums.  logs: rank 0's {boundary: ForceLog} and StepLog (as "steps"), whose
    rows go in /history.  hook(stage) is a test hook called between the parts of the write."""
    t0 = time.perf_counter()
    final = os.path.join(directory(out_dir), f"ckpt_{s.step:08d}.h5")
    tmp = final + ".tmp"
    if comm.rank == 0:
        os.makedirs(directory(out_dir), exist_ok=True)
    comm.Barrier()
    lo, nodes = _node_records(comm, mesh, s)
    w = None
    try:
        prt = ParticleBlocks(comm, mesh, s.parts)
        w = h5.Writer(comm, tmp)
        w.attrs(format=FORMAT, version=VERSION, step=s.step, time=s.t, dt=solver.dt,
                seeded=s.seeded, outflow=s.outflow, deleted=s.deleted,
                has_prev=s.V_prev is not None, has_pi_prev=s.Pi_prev is not None,
                fingerprint=mesh.fingerprint, n_nodes=mesh.n_nodes, n_cells=mesh.n_cells,
                ranks=comm.size, case_json=json.dumps(case, sort_keys=True),
                case_toml=to_toml(case), written=time.strftime("%Y-%m-%d %H:%M:%S"))
        c = solver.counters
        w.attrs("counters", substeps=comm.allreduce(c.substeps), overruns=comm.allreduce(c.overruns),
                empty_nodes=comm.allreduce(c.empty_nodes),
                backtrack_failed=comm.allreduce(c.backtrack_failed))
        sums = {}
        for name, key in NODE_DATA.items():
            w.block(name, lo, nodes[key])
            sums[name] = h5.checksum(comm, nodes[key], lo)
        if hook:
            hook("nodes")
        for k in P.CHECKPOINT_FIELDS:
            rows = prt.field(k)
            w.block(f"particles/{k}", prt.lo, rows)
            sums[f"particles/{k}"] = h5.checksum(comm, rows, prt.lo)
            del rows
        w.attrs("checksums", **{k: np.uint64(v) for k, v in sums.items()})
        names = comm.bcast(sorted(logs) if comm.rank == 0 else None, root=0)
        for name in names:
            rows = np.array(logs[name].rows, dtype=float) if comm.rank == 0 else None
            if rows is not None and rows.size == 0:
                rows = np.zeros((0, len(logs[name].header)))
            w.root(f"history/{name}", rows)
    finally:
        try:
            if w is not None:
                w.close()
        finally:
            s.parts.sort()        # the order a restart gives them (ParticleBlocks regroups)
    if comm.rank == 0:
        fd = os.open(tmp, os.O_RDONLY)
        os.fsync(fd)
        os.close(fd)
        os.replace(tmp, final)
        for _, old in complete(out_dir)[:-keep]:
            os.remove(old)
        for stale in glob.glob(os.path.join(directory(out_dir), "*.h5.tmp")):
            os.remove(stale)
    comm.Barrier()
    return final, time.perf_counter() - t0


def _node_records(comm, mesh, s):
    """(lo, records): this rank's block [lo, hi) of the nodes in the file's (mesh) order, with
    the fields of NODE_DATA (zeros for the previous-step fields a fresh state has not)."""
    n, d = mesh.n_own_nodes, mesh.dim
    Vp = s.V_prev[:n] if s.V_prev is not None else np.zeros((n, d))
    Ap = s.A_prev[:n] if s.V_prev is not None else np.zeros((n, d))
    Gp = s.Pi_prev[:n] if s.Pi_prev is not None else np.zeros((n, d))
    nodes = records(mid=mesh.node_mid[:n], V=s.V.own, p=s.p.own[:, 0], Vp=Vp, Ap=Ap, Gp=Gp)
    nodes = exchange(comm, block_rank(nodes["mid"], mesh.n_nodes, comm.size), nodes)
    lo, hi = block(mesh.n_nodes, comm.size, comm.rank)
    nodes = nodes[np.argsort(nodes["mid"])]
    check_all(comm, np.array_equal(nodes["mid"], np.arange(lo, hi)),
              f"checkpoint: rank {comm.rank} did not receive its block of nodes")
    return lo, nodes


# ----------------------------------------------------------------------------- reading
def _flat(d, prefix=""):
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and k not in ("params", "petsc_options"):
            out.update(_flat(v, key + "."))
        else:
            out[key] = v
    return out


def case_differences(old, new):
    """Keys (section.key) whose values differ between two resolved cases, except those a
    restart may change."""
    a, b = _flat(old), _flat(new)
    for k in set(b) - set(a):       # a key added since the checkpoint was written: its default,
        sec, _, key = k.partition(".")   # or the behaviour of before where that changed
        typ_default = SCHEMA.get(sec, {}).get(key)
        if k in ABSENT_MEANS:
            a[k] = ABSENT_MEANS[k]
        elif typ_default is not None and typ_default[1] is not REQUIRED:
            a[k] = typ_default[1]
    diffs = []
    for k in sorted(set(a) | set(b)):
        if k in MAY_CHANGE or k.split(".")[0] in MAY_CHANGE_SECTIONS:
            continue
        if k.startswith("boundary.") and k in a and k in b:
            continue        # a boundary's value (not its name or kind: the key itself)
        if json.dumps(a.get(k), sort_keys=True) != json.dumps(b.get(k), sort_keys=True):
            diffs.append(f"{k}: {a.get(k, '(absent)')!r} in the checkpoint, {b.get(k, '(absent)')!r} now")
    return diffs


def header(path):
    """The attributes of a checkpoint, checked for format and version (any rank, serially)."""
    import h5py
    if not os.path.isfile(path):
        raise CheckpointError(f"checkpoint {path!r} does not exist")
    try:
        with h5py.File(path, "r") as f:
            attrs = dict(f.attrs)
            groups = set(f)
    except OSError as e:
        raise CheckpointError(f"checkpoint {path!r} is truncated or not an HDF5 file ({e})") from None
    if attrs.get("format") != FORMAT:
        raise CheckpointError(f"{path!r} is an HDF5 file but not a pfem2mpi checkpoint "
                              f"(no format = {FORMAT!r} attribute)")
    if int(attrs.get("version", -1)) != VERSION:
        raise CheckpointError(f"checkpoint {path!r} has format version {attrs.get('version')}; "
                              f"this pfem2mpi reads version {VERSION}")
    missing = {"nodes", "particles", "history"} - groups
    if missing:
        raise CheckpointError(f"checkpoint {path!r} is incomplete: no {sorted(missing)}")
    return attrs


def check_case(path, attrs, case):
    """Raise CheckpointError if `case` differs from the checkpoint's in a key that matters."""
    old = json.loads(attrs["case_json"])
    diffs = case_differences(old, case)
    if diffs:
        raise CheckpointError(f"checkpoint {path!r} was written for another case: " + "; ".join(diffs)
                              + " (only time.end, time.max_steps, time.dt, time.max_cfl, [output], "
                              "[checkpoint], forces.average_from/smooth_time, [initial], "
                              "mesh.max_cells, [reference], solver.factorise, solver.petsc_options "
                              "and the boundaries' values may change)")


def check_mesh(path, attrs, mesh):
    if attrs["fingerprint"] != mesh.fingerprint or int(attrs["n_nodes"]) != mesh.n_nodes:
        raise CheckpointError(
            f"checkpoint {path!r} was written for another mesh ({int(attrs['n_nodes'])} nodes, "
            f"{int(attrs['n_cells'])} cells, fingerprint {attrs['fingerprint']}); this case's mesh "
            f"has {mesh.n_nodes} nodes, {mesh.n_cells} cells, fingerprint {mesh.fingerprint}")


def read(comm, path, mesh, solver, attrs):
    """The State stored in checkpoint `path` on this run's partition (collective): nodal fields
    for every local node, and every particle on the rank that owns its cell, sorted by (local
    cell, id) as the writing run sorted them.  Returns (state, history rows)."""
    import h5py
    from .solver import Nodal, State

    N, Nc, n = mesh.n_nodes, mesh.n_cells, mesh.n_own_nodes
    lo, hi = block(N, comm.size, comm.rank)
    err = None
    blocks, sums, Np, plo = {}, {}, 0, 0
    try:
        with h5py.File(path, "r") as f:
            for name in NODE_DATA:
                if name in OPTIONAL_NODE_DATA and name not in f:
                    continue
                blocks[name] = h5.read_block(f[name], lo, hi)
            Np = f["particles/pid"].shape[0]
            plo, phi = block(Np, comm.size, comm.rank)
            for k in P.CHECKPOINT_FIELDS:
                blocks[f"particles/{k}"] = h5.read_block(f[f"particles/{k}"], plo, phi)
            sums = {k: int(v) for k, v in f["checksums"].attrs.items()} if "checksums" in f else {}
            hist = {k: f[f"history/{k}"][...] for k in f["history"]} if comm.rank == 0 else None
    except (OSError, KeyError, ValueError) as e:
        err = f"checkpoint {path!r} cannot be read on rank {comm.rank}: it is truncated or damaged ({e})"
    check_all(comm, err is None, err)
    check_contents(comm, path, blocks, sums, lo, plo, Nc)
    has_pi_prev = bool(attrs.get("has_pi_prev", False)) and "nodes/pressure_gradient_prev" in blocks
    blockvals = np.concatenate([blocks["nodes/velocity"], blocks["nodes/pressure"][:, None],
                                blocks["nodes/velocity_prev"], blocks["nodes/acceleration_prev"]]
                               + ([blocks["nodes/pressure_gradient_prev"]] if has_pi_prev else []),
                               axis=1)
    prt = {k: blocks.pop(f"particles/{k}") for k in P.CHECKPOINT_FIELDS}
    del blocks

    vals = fetch(comm, mesh.node_mid[:n], lo, blockvals)
    d = mesh.dim
    V, p = Nodal(mesh, d), Nodal(mesh, 1)
    V.own[:] = vals[:, 0:d]
    p.own[:, 0] = vals[:, d]
    V.update()
    p.update()
    prev = Nodal(mesh, d)
    V_prev = A_prev = None
    if bool(attrs["has_prev"]):
        prev.own[:] = vals[:, d + 1:2 * d + 1]
        prev.update()
        V_prev = prev.a.copy()
        prev.own[:] = vals[:, 2 * d + 1:3 * d + 1]
        prev.update()
        A_prev = prev.a.copy()
    Pi_prev = None
    if has_pi_prev:
        prev.own[:] = vals[:, 3 * d + 1:4 * d + 1]
        prev.update()
        Pi_prev = prev.a.copy()

    parts = _particles_to_owners(comm, mesh, prt, path)
    total = comm.allreduce(len(parts))
    check_all(comm, total == Np, f"checkpoint {path!r}: {Np} particles stored but {total} placed")

    s = State(V, p, parts, t=float(attrs["time"]), step=int(attrs["step"]), V_prev=V_prev,
              A_prev=A_prev, Pi_prev=Pi_prev, seeded=int(attrs["seeded"]), outflow=int(attrs["outflow"]),
              deleted=int(attrs["deleted"]))
    return s, hist


def _particles_to_owners(comm, mesh, prt, path):
    """The Particles of this rank's cells from the file blocks prt ({field: rows}, emptied as
    it goes), sorted by (local cell, id): each particle straight to the rank that owns its
    cell, one field at a time (records of all the fields and their copies stood 120 MB a rank
    above a fresh run's peak on DFG 3D-1Z), the owners of the distinct cells of this rank's
    block looked up in the cells' directory (the rank of each cell's block)."""
    nco, Nc = mesh.n_own_cells, mesh.n_cells
    mine = records(cell=mesh.cell_gid[:nco], rank=np.full(nco, comm.rank, dtype=np.int64))
    mine = exchange(comm, block_rank(mine["cell"], Nc, comm.size), mine)
    clo, chi = block(Nc, comm.size, comm.rank)
    owner = np.full(chi - clo, -1, dtype=np.int64)
    owner[mine["cell"] - clo] = mine["rank"]
    check_all(comm, bool((owner >= 0).all()), f"checkpoint {path!r}: particle cells do not match the mesh")
    cells, at = np.unique(prt["cell"], return_inverse=True)
    route = Route(comm, fetch(comm, cells, clo, owner)[at])
    del cells, at
    got = {k: route.send(prt.pop(k)) for k in P.CHECKPOINT_FIELDS}
    gids = mesh.cell_gid[:nco]
    order = np.argsort(gids)
    parts = P.Particles(len(got["pid"]), dim=mesh.dim)
    parts.cell[:] = order[np.searchsorted(gids[order], got.pop("cell"))]
    for k in ("x", "v", "pid"):
        getattr(parts, k)[:] = got.pop(k)
    parts.sort()
    return parts


def check_contents(comm, path, blocks, sums, lo, plo, n_cells):
    """Collective: the blocks read from checkpoint `path` are what was written (checksums, when
    the file has them) and hold a state (finite fields, particle cells of the mesh); a damaged
    file ends the run here, before the run directory is written."""
    shapes = {k: (a.dtype.kind, a.shape[1:]) for k, a in blocks.items()}
    d = shapes["nodes/velocity"][1]
    want = {"nodes/velocity": ("f", d), "nodes/pressure": ("f", ()), "nodes/velocity_prev": ("f", d),
            "nodes/acceleration_prev": ("f", d), "nodes/pressure_gradient_prev": ("f", d),
            "particles/x": ("f", d), "particles/v": ("f", d),
            "particles/pid": ("i", ()), "particles/cell": ("i", ())}
    kinds_ok = (all(shapes.get(k) == want[k] for k in want if k not in OPTIONAL_NODE_DATA or k in shapes)
                and d in ((2,), (3,)))
    lengths_ok = (len({len(blocks[k]) for k in blocks if k.startswith("nodes/")}) == 1
                  and len({len(blocks[k]) for k in blocks if k.startswith("particles/")}) == 1)
    check_all(comm, kinds_ok and lengths_ok, f"checkpoint {path!r} is damaged: its datasets do not "
                                             "have the types and shapes of a checkpoint")
    for name in sorted(blocks):                # the same order on every rank (collectives)
        if name in sums:
            got = h5.checksum(comm, blocks[name], plo if name.startswith("particles/") else lo)
            check_all(comm, got == sums[name], f"checkpoint {path!r} is damaged: {name} does not "
                                               "match the checksum it was written with")
    for name, a in sorted(blocks.items()):
        if a.dtype.kind == "f":
            check_all(comm, bool(np.isfinite(a).all()),
                      f"checkpoint {path!r} is damaged: {name} holds values that are not finite")
    cell = blocks["particles/cell"]
    check_all(comm, bool(((cell >= 0) & (cell < n_cells)).all()),
              f"checkpoint {path!r} is damaged: particle cells outside the mesh's 0 .. {n_cells - 1}")


def restore_counters(comm, path, solver):
    """The solver counters summed over ranks at the checkpoint go to rank 0 (the summary sums)."""
    import h5py
    if comm.rank == 0:
        with h5py.File(path, "r") as f:
            c = dict(f["counters"].attrs)
        solver.counters.substeps = int(c["substeps"])
        solver.counters.overruns = int(c["overruns"])
        solver.counters.empty_nodes = int(c["empty_nodes"])
        solver.counters.backtrack_failed = int(c["backtrack_failed"])


def open_checkpoint(comm, spec, out_dir, case):
    """Resolve --restart, check the header and the case on rank 0; returns (path, attrs) on every
    rank or raises RunError with the reason on every rank."""
    def go():
        path = resolve(spec, out_dir)
        attrs = header(path)
        check_case(path, attrs, case)
        return path, {k: (v.item() if hasattr(v, "item") else v) for k, v in attrs.items()}
    res = on_root(comm, go)
    return comm.bcast(res, root=0)
