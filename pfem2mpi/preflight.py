"""`python -m pfem2mpi check CASE.toml`: validate a case and its mesh and say what a run would
do (mesh, boundary map, dt and an estimated CFL, particles, partition), without running it.

Everything happens on rank 0; the verdict is broadcast, so under mpirun all ranks stop together.
"""
import numpy as np

from mpi4py.MPI import COMM_SELF

from .boundary import check_names, require_finite
from .config import PATH_CFL, check_dimension
from .expr import evaluate_at
from .fem import describe_solver
from .mesh import cell_work, metis_partition, mesh_source, neighbours, read_gmsh
from .simplex import cell_geometry


def describe(case, ranks, allow_geo=False):
    """Rank 0: the report (text); raises RunError / CaseError on a problem.  allow_geo:
    mesh.read_gmsh."""
    path = mesh_source(case)
    gm = read_gmsh(path, case["mesh"]["size_factor"], case["mesh"]["max_cells"], allow_geo)
    check_names(gm.names, case, path)
    d = gm.dim
    check_dimension(case, d, repr(path))
    nbr, _ = neighbours(gm.cells, len(gm.points))
    N, Nc = len(gm.points), len(gm.cells)
    h = cell_geometry(gm.points, gm.cells)[3]
    cells, facets = ("triangles", "edges") if d == 2 else ("tetrahedra", "faces")
    out = [f"case {case['name']}: ok",
           f"mesh {path}: {N} nodes, {Nc} {cells}, cell size h = "
           f"{'sqrt(2 area)' if d == 2 else '(6 volume)^(1/3)'} "
           f"min {h.min():.4g} mean {h.mean():.4g} max {h.max():.4g}; "
           f"bounding box {gm.points.min(0).round(6).tolist()} - {gm.points.max(0).round(6).tolist()}"]

    out.append("boundaries:")
    src = case.get("source", "the case")
    t_samples = np.linspace(0.0, case["time"]["end"], 21)
    u_bnd = 0.0
    for b, name in enumerate(gm.names):
        edges = gm.bedges[gm.btag == b]
        nodes = np.unique(edges)
        bc = case["boundary"][name]
        if "velocity" in bc:
            ev = tuple(bc["velocity"])
            sp = 0.0
            for t in t_samples:
                v = np.stack([evaluate_at(e, gm.points[nodes], t) for e in ev], axis=1)
                require_finite(COMM_SELF, v, gm.points[nodes], nodes, src,
                               f"boundary.{name}.velocity", ev, t)
                sp = max(sp, float(np.linalg.norm(v, axis=1).max()))
            u_bnd = max(u_bnd, sp)
            what = f"velocity {bc['velocity']} (max speed {sp:.4g} over t in [0, end])  particles held inside"
        else:
            for t in t_samples:
                require_finite(COMM_SELF, evaluate_at(bc["pressure"], gm.points[nodes], t),
                               gm.points[nodes], nodes, src, f"boundary.{name}.pressure",
                               (bc["pressure"],), t)
            what = f"pressure {bc['pressure']!r}  open: particles leave here"
        out.append(f"  {name:14s} {len(edges):6d} {facets} {len(nodes):6d} nodes  {what}")
    if not any("pressure" in case["boundary"][n] for n in gm.names):
        out.append("  (no pressure boundary: the pressure is fixed to 0 at one node)")

    f = case["fluid"]
    nu = f["viscosity"] / f["density"]
    ev = tuple(case["initial"]["velocity"])
    v0 = np.stack([evaluate_at(e, gm.points, 0.0) for e in ev], axis=1)
    require_finite(COMM_SELF, v0, gm.points, np.arange(len(gm.points)), src, "initial.velocity",
                   ev, 0.0)
    u0 = float(np.linalg.norm(v0, axis=1).max())
    ep = case["initial"]["pressure"]
    require_finite(COMM_SELF, evaluate_at(ep, gm.points, 0.0), gm.points, np.arange(len(gm.points)), src,
                   "initial.pressure", (ep,), 0.0)
    fc = case["forces"]
    U = max(u0, u_bnd, fc["reference_velocity"] if fc["boundaries"] else 0.0)
    t = case["time"]
    dt = t["dt"]
    steps = int(round(t["end"] / dt))
    if t["max_steps"]:
        steps = min(steps, t["max_steps"])
    out.append(f"fluid: density {f['density']:g}, viscosity {f['viscosity']:g} (nu = {nu:.4g})"
               + (f", Re = U_ref L_ref / nu = {fc['reference_velocity'] * fc['reference_length'] / nu:.4g}"
                  if fc["boundaries"] else ""))
    out.append(f"time: dt {dt:g}, end {t['end']:g}: {steps} steps")
    cfl_small, cfl_mean = U * dt / h.min(), U * dt / h.mean()
    out.append(f"estimated CFL with U = {U:.4g} (the largest initial, boundary or reference speed): "
               f"{cfl_small:.3g} in the smallest cell, {cfl_mean:.3g} in a mean cell "
               f"(the run stops above time.max_cfl = {t['max_cfl']:g}; wakes reach about 1.5 U)")
    if cfl_small > t["max_cfl"]:
        out.append("  warning: the estimate already exceeds time.max_cfl")
    if case["solver"]["pressure_gradient"] == "path" and 1.5 * cfl_small > PATH_CFL:
        out.append(f"  warning: solver.pressure_gradient = 'path' grows grid-scale waves above a max "
                   f"CFL of about {PATH_CFL:g}; use 'trapezoidal' (see solver.py)")
    visc = nu * dt / h.min() ** 2
    out.append(f"viscous number nu dt / h_min^2 = {visc:.3g}")

    pc = case["particles"]
    out.append(f"particles: {(d + 1) * Nc * pc['initial_per_subelement']} at the start "
               f"({pc['initial_per_subelement']} per sub-element, kept within "
               f"[{pc['min_per_subelement']}, {pc['max_per_subelement']}]); sub-steps of "
               f"{pc['substep_courant']:g} h, at most {pc['max_substeps']} per step "
               f"(so paths up to {pc['substep_courant'] * pc['max_substeps']:.3g} cells per step)")
    sv = case["solver"]
    how = [describe_solver(p, d, rows, ranks, sv["factorise"], sv["petsc_options"])
           for p, rows in (("vel_", d * N), ("p_", N))]
    out.append(f"constant systems (solver.factorise = {sv['factorise']!r}): viscous, {d * N} rows: "
               f"{how[0]}; pressure, {N} rows: {how[1]}")
    if ranks > 1:
        work = cell_work(gm, case)
        part = metis_partition(gm.cells, N, ranks, work)
        cnt = np.bincount(part, minlength=ranks)
        sub = np.bincount(part, weights=work[:, 1], minlength=ranks)
        cut = int(((nbr >= 0) & (part[np.maximum(nbr, 0)] != part[:, None])).sum() // 2)
        out.append(f"partition for {ranks} ranks (METIS, balancing cells and expected streamline "
                   f"sub-steps): cells per rank {cnt.min()} - {cnt.max()}, imbalance (max / mean) "
                   f"of cells {cnt.max() / cnt.mean():.3f} and of sub-steps "
                   f"{sub.max() / sub.mean():.3f}, {cut} cut {facets}")
    else:
        out.append("partition: 1 rank (give --ranks N to see a METIS partition)")
    ck, o = case["checkpoint"], case["output"]
    out.append("output: forces of " + (", ".join(fc["boundaries"]) or "no boundary")
               + (f"; fields every {o['every']} steps" if o["every"] else "; final fields only")
               + ("; particles" if o["particles"] else "")
               + (f"; checkpoints every {ck['every']} steps" if ck["every"] else "; checkpoints")
               + f"{' and ' if ck['every'] else ' '}at the end, keeping {ck['keep']}")
    return "\n".join(out)
