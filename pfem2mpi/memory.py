"""Where a rank's memory goes (summary.json `memory`): the bytes held by the numpy arrays and the
PETSc matrices of the mesh, the particles and the solver, next to the resident set size at
start-up and at its peak.  The factors and preconditioners of the constant systems are measured
by the resident memory their set-up added (solver.build_operators); what is left between the
sum and the peak is PETSc's and MPI's own storage, numba's code and the step's temporaries."""
import numpy as np
from petsc4py import PETSc

MB = 2.0 ** 20


def _root(a):
    while isinstance(a.base, np.ndarray):
        a = a.base
    return a


def held_bytes(obj, seen, depth=3):
    """Bytes of the numpy arrays and PETSc matrices reachable from obj through attributes,
    dict values, lists and tuples (depth levels down), each buffer counted once over `seen`
    (a set of ids shared between calls, so that what one object shares with another counts
    for the first).  Vectors are left out: a Nodal field's Vec is its array."""
    if isinstance(obj, np.ndarray):
        r = _root(obj)
        if id(r) in seen:
            return 0
        seen.add(id(r))
        return int(r.nbytes)
    if isinstance(obj, PETSc.Mat):
        if id(obj) in seen or obj.handle == 0:
            return 0
        seen.add(id(obj))
        info = obj.getInfo()
        idx = np.dtype(PETSc.IntType).itemsize
        # values, one column index per stored block (AIJ: per entry), block-row pointers
        bs = obj.getBlockSize() if obj.getType().endswith("baij") else 1
        nz = info["nz_allocated"]
        return int(nz * 8 + (nz / bs ** 2 + obj.getLocalSize()[0] / bs) * idx)
    if depth == 0 or id(obj) in seen:
        return 0
    seen.add(id(obj))
    if isinstance(obj, dict):
        items = obj.values()
    elif isinstance(obj, (list, tuple)):
        items = obj
    elif hasattr(obj, "__dict__"):
        items = vars(obj).values()
    else:
        return 0
    return sum(held_bytes(v, seen, depth - 1) for v in items)


def held_mb(parts):
    """{name: MB} for the (name, object) pairs in `parts`, in order (earlier names keep what
    they share with later ones)."""
    seen = set()
    return {name: held_bytes(obj, seen) / MB for name, obj in parts}
