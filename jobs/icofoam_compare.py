"""pfem2mpi side by side with OpenFOAM's icoFoam on the same mesh, the same cores.

    .venv/bin/python jobs/icofoam_compare.py cases/dfg_2d2.toml --ranks 2
    .venv/bin/python jobs/icofoam_compare.py cases/dfg_2d2.toml --ranks 2 --pfem2 results/dfg_2d2
    .venv/bin/python jobs/icofoam_compare.py cases/dfg_3d1z.toml --ranks 2 --end 4 \
        --set forces.average_from=3.0 --non-orth 1
    .venv/bin/python jobs/icofoam_compare.py cases/cavity3d_re100.toml --ranks 2 --dt 0.005 --non-orth 1
    .venv/bin/python jobs/verify.py ethier_steinman --hs 0.0625 --cfl 2 --out results/es
    .venv/bin/python jobs/icofoam_compare.py results/es/ethier_steinman_h0.0625_cfl2/case.in.toml \
        --ranks 2 --exact ethier_steinman --dt 0.0013

OpenFOAM: Debian's package (`sudo apt-get install openfoam`, OpenFOAM v1912); without it the
script says so and exits with status 0.

What it does
1. The case's gmsh mesh (the same file pfem2mpi reads) becomes an OpenFOAM polyMesh, written
   directly: in 3D the tetrahedra themselves, in 2D a one-cell-thick layer of prisms from the
   triangles (front and back patches `empty`); the other patches are named as the gmsh
   physical groups; `checkMesh` must pass.
2. Boundary and initial conditions come from the case file: a velocity boundary is fixedValue
   (the expression evaluated at the face centres; a time-dependent one is sampled there at
   MAPPED_SAMPLES + 1 times and interpolated in time, timeVaryingMappedFixedValue), a
   pressure boundary is fixedValue p (kinematic, p / rho) with zeroGradient U.
3. icoFoam as the paper ran it: Euler in time, Gauss linear, 2 PISO correctors
   (--non-orth non-orthogonal correctors: 0 for 2D prisms, 1 for tetrahedra), tolerance 1e-6
   (GAMG for p, symGaussSeidel for U), dt set for a max Courant number about 1 (--co; the
   estimate is rough, the measured maximum is reported; --dt sets it), forceCoeffs on the
   case's force boundaries and probes of p at its pressure_points, decomposed with `simple`
   (equal cell counts in x slabs; Debian's build has no scotch) and run with
   `mpirun -np N icoFoam -parallel`.
4. pfem2mpi on the same mesh and ranks (or an existing run directory with --pfem2).
5. Both force histories go through pfem2mpi's own statistics (forces.statistics, the same
   window and smoothing) and are printed side by side against the case's reference values, with
   the wall time per simulated second and the speed ratio; steady cases also get Delta p and
   the time from which c_D and Delta p stay within --settle of their final means.  A case
   without forces (the lid-driven cube) compares the final velocity fields cell by cell; with
   --exact (a case written by jobs/verify.py) both against the exact solution.
   Written to --out: compare.json and compare.md, and the OpenFOAM case in foam/.
"""
import argparse
import json
import math
import os
import re
import shutil
import subprocess
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
BASHRC = "/usr/share/openfoam/etc/bashrc"
# OpenFOAM's Courant number Co = 0.5 dt sum_f |U . S_f| / V, averaged over the directions of U,
# is |U| dt / (COURANT_H[d] h) on a regular simplex of size h = (d! V)^(1/d): an equilateral
# triangle extruded to a prism gives 0.49, a regular tetrahedron 0.31
COURANT_H = {2: 0.5, 3: 0.3}

HEADER = """FoamFile
{{
    version     2.0;
    format      ascii;
    class       {cls};
    object      {obj};
}}
"""


def foam_available():
    return shutil.which("icoFoam") is not None and os.path.isfile(BASHRC)


def foam(cmd, cwd, log):
    """Run an OpenFOAM command line in the OpenFOAM environment; returns wall seconds."""
    t0 = time.perf_counter()
    with open(log, "w") as f:
        r = subprocess.run(["bash", "-c", f"source {BASHRC} >/dev/null 2>&1; {cmd}"], cwd=cwd,
                           stdout=f, stderr=subprocess.STDOUT,
                           env=dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1",
                                    OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1"))
    if r.returncode != 0:
        sys.exit(f"`{cmd}` failed ({r.returncode}); see {log}:\n" + open(log).read()[-3000:])
    return time.perf_counter() - t0


def write(path, cls, obj, body):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        f.write(HEADER.format(cls=cls, obj=obj) + body)


def vec_rows(v):
    """A bare OpenFOAM list of vectors: the count, then one (x y z) a line."""
    return f"{len(v)}\n(\n" + "\n".join(f"({a:.12g} {b:.12g} {c:.12g})" for a, b, c in v) + "\n)"


def vec_list(v):
    return "nonuniform List<vector> " + vec_rows(v)


def scalar_list(v):
    return f"nonuniform List<scalar> {len(v)}\n(\n" + "\n".join(f"{a:.12g}" for a in v) + "\n)"


# ----------------------------------------------------------------------------- the mesh
def polymesh(gm, dz, out):
    """An OpenFOAM polyMesh of gm's simplices: the tetrahedra themselves in 3D; in 2D a
    one-cell-thick layer of prisms (the triangles extruded by dz; front and back `empty`).

    Faces: the interior facets (upper-triangular order: by owner, then neighbour), then every
    boundary group's facets, then (2D) the back and front triangles.  A facet's vertices in
    simplex.FACES order turn so that the right-hand normal points out of its cell (simplex.py),
    which is OpenFOAM's rule: from owner to neighbour, or out of the domain.  Returns the
    patches as (name, first face, number of faces, facet node ids (n, d) or None)."""
    from pfem2mpi import simplex
    from pfem2mpi.mesh import boundary_map, neighbours
    d, N, Nc = gm.dim, len(gm.points), len(gm.cells)
    nbr, facet_nodes = neighbours(gm.cells, N)
    bnd = boundary_map(gm, nbr, facet_nodes)
    F = gm.cells[:, simplex.FACES[d]]                 # (Nc, d + 1, d), oriented out of the cell

    def faces_of(c, k):
        f = F[c, k]
        return f if d == 3 else np.stack([f[:, 0], f[:, 1], f[:, 1] + N, f[:, 0] + N], axis=1)

    c, k = np.nonzero(nbr >= 0)
    keep = c < nbr[c, k]                      # each interior facet once, owned by the lower cell
    c, k = c[keep], k[keep]
    order = np.lexsort((nbr[c, k], c))
    c, k = c[order], k[order]
    faces, owner, neigh = [faces_of(c, k)], [c], nbr[c, k]
    patches, start = [], len(c)
    for t, name in enumerate(gm.names):
        cb, kb = np.nonzero(bnd == t)
        faces.append(faces_of(cb, kb))
        owner.append(cb)
        patches.append((name, start, len(cb), F[cb, kb]))
        start += len(cb)
    if d == 2:
        faces += [gm.cells[:, [0, 2, 1]], gm.cells + N]
        owner += [np.arange(Nc), np.arange(Nc)]
        patches.append(("frontAndBack", start, 2 * Nc, None))
        pts = np.vstack([np.c_[gm.points, np.zeros(N)], np.c_[gm.points, np.full(N, dz)]])
    else:
        pts = gm.points

    pm = os.path.join(out, "constant", "polyMesh")
    write(os.path.join(pm, "points"), "vectorField", "points",
          f"{len(pts)}\n(\n" + "\n".join(f"({x:.15g} {y:.15g} {z:.15g})" for x, y, z in pts) + "\n)\n")
    lines = [f"{len(f)}({' '.join(map(str, f))})" for blk in faces for f in blk]
    write(os.path.join(pm, "faces"), "faceList", "faces", f"{len(lines)}\n(\n" + "\n".join(lines) + "\n)\n")
    own = np.concatenate(owner)
    write(os.path.join(pm, "owner"), "labelList", "owner",
          f"{len(own)}\n(\n" + "\n".join(map(str, own)) + "\n)\n")
    write(os.path.join(pm, "neighbour"), "labelList", "neighbour",
          f"{len(neigh)}\n(\n" + "\n".join(map(str, neigh)) + "\n)\n")
    return patches


def boundary_file(out, patches, kinds):
    body = f"{len(patches)}\n(\n"
    for name, start, nf, _ in patches:
        typ = "empty" if name == "frontAndBack" else kinds[name]
        body += f"    {name}\n    {{\n        type {typ};\n        nFaces {nf};\n        startFace {start};\n    }}\n"
    write(os.path.join(out, "constant", "polyMesh", "boundary"), "polyBoundaryMesh", "boundary",
          body + ")\n")


# ----------------------------------------------------------------------------- the case
def vectors(v):
    """(n, 2) or (n, 3) values as OpenFOAM vectors (z = 0 in 2D)."""
    return np.c_[v, np.zeros((len(v), 3 - v.shape[1]))]


def foam_case(case, gm, out, dt, end, ranks, non_orth=0):
    from pfem2mpi.expr import evaluate_at, variables
    d = gm.dim
    dz = 0.1 * float(np.ptp(gm.points[:, 1]))
    patches = polymesh(gm, dz, out)
    rho, mu = case["fluid"]["density"], case["fluid"]["viscosity"]
    kinds, U_bc, p_bc = {}, [], []
    velocity = [(n, case["boundary"][n]["velocity"], gm.points[f].mean(axis=1), face_vectors(gm, f, dz))
                for n, _, _, f in patches if n != "frontAndBack" and "velocity" in case["boundary"][n]]
    balance = len(velocity) == sum(n != "frontAndBack" for n, _, _, _ in patches)
    mapped = {}
    if any(isinstance(e, str) and "t" in variables(e) for _, ex, _, _ in velocity for e in ex):
        mapped = mapped_velocities(out, velocity, end, dz, balance)
    steady = dict(zip([n for n, _, _, _ in velocity], velocity_values(velocity, 0.0, balance)))
    for name, _, nf, facets in patches:
        if name == "frontAndBack":
            U_bc.append(f"    {name} {{ type empty; }}")
            p_bc.append(f"    {name} {{ type empty; }}")
            continue
        bc = case["boundary"][name]
        mid = gm.points[facets].mean(axis=1)
        if "velocity" in bc:
            v = steady[name]
            wall = not v.any() and name not in mapped
            kinds[name] = "wall" if wall else "patch"
            if name in mapped:
                U_bc.append(mapped[name])
            else:
                val = "uniform (0 0 0)" if wall else vec_list(v)
                U_bc.append(f"    {name}\n    {{\n        type fixedValue;\n        value {val};\n    }}")
            p_bc.append(f"    {name} {{ type zeroGradient; }}")
        else:
            kinds[name] = "patch"
            pv = evaluate_at(bc["pressure"], mid, 0.0) / rho
            U_bc.append(f"    {name} {{ type zeroGradient; }}")
            p_bc.append(f"    {name}\n    {{\n        type fixedValue;\n        value "
                        f"{scalar_list(pv)};\n    }}")
    boundary_file(out, patches, kinds)
    cc = gm.points[gm.cells].mean(axis=1)
    U0 = np.stack([evaluate_at(e, cc, 0.0) for e in case["initial"]["velocity"]], 1)
    internal = "uniform (0 0 0)" if not U0.any() else vec_list(vectors(U0))
    write(os.path.join(out, "0", "U"), "volVectorField", "U",
          f"dimensions [0 1 -1 0 0 0 0];\ninternalField {internal};\nboundaryField\n{{\n"
          + "\n".join(U_bc) + "\n}\n")
    write(os.path.join(out, "0", "p"), "volScalarField", "p",
          "dimensions [0 2 -2 0 0 0 0];\ninternalField uniform 0;\nboundaryField\n{\n"
          + "\n".join(p_bc) + "\n}\n")
    write(os.path.join(out, "constant", "transportProperties"), "dictionary", "transportProperties",
          f"nu {mu / rho:.12g};\n")
    write(os.path.join(out, "system", "controlDict"), "dictionary", "controlDict", f"""
application icoFoam;
startFrom startTime; startTime 0; stopAt endTime; endTime {end!r};
deltaT {dt!r};
writeControl runTime; writeInterval {end!r}; purgeWrite 1;
writeFormat ascii; writePrecision 10; timeFormat general; timePrecision 8;
runTimeModifiable false;
functions
{{
{function_objects(case, d, dz)}}}
""")
    write(os.path.join(out, "system", "fvSchemes"), "dictionary", "fvSchemes", """
ddtSchemes { default Euler; }
gradSchemes { default Gauss linear; }
divSchemes { default none; div(phi,U) Gauss linear; }
laplacianSchemes { default Gauss linear corrected; }
interpolationSchemes { default linear; }
snGradSchemes { default corrected; }
""")
    write(os.path.join(out, "system", "fvSolution"), "dictionary", "fvSolution", """
solvers
{
    p { solver GAMG; smoother GaussSeidel; tolerance 1e-06; relTol 0.05; }
    pFinal { $p; relTol 0; }
    U { solver smoothSolver; smoother symGaussSeidel; tolerance 1e-06; relTol 0; }
}
PISO { nCorrectors 2; nNonOrthogonalCorrectors NONORTH; pRefCell 0; pRefValue 0; }
""".replace("NONORTH", str(non_orth)))
    write(os.path.join(out, "system", "decomposeParDict"), "dictionary", "decomposeParDict",
          f"numberOfSubdomains {ranks};\nmethod simple;\n"
          f"simpleCoeffs {{ n ({ranks} 1 1); delta 0.001; }}\n")


# a time-dependent velocity boundary is sampled at this many times over the run, at the face
# centres, and interpolated linearly in time by OpenFOAM (timeVaryingMappedFixedValue)
MAPPED_SAMPLES = 100


def face_vectors(gm, facets, dz):
    """Outward area vectors (n, 3) of boundary facets (polymesh's orientation; 2D: the extruded
    quadrilaterals)."""
    if gm.dim == 3:
        p = gm.points[facets]
        return 0.5 * np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    a, b = (np.c_[gm.points[facets[:, k]], np.zeros(len(facets))] for k in (0, 1))
    up = np.array([0.0, 0.0, dz])
    return 0.5 * np.cross(b + up - a, a + up - b)


def velocity_values(patches, t, balance):
    """The velocity boundaries' values [(n, 3) per patch] at the face centres at time t, for
    the velocity boundaries [(name, exprs, mid, S)] (S: the faces' outward area vectors).  With
    `balance` (no pressure boundary: icoFoam then needs the boundary fluxes to cancel, and the
    face-centre values of a divergence-free field cancel only to the mesh's accuracy) the net
    flux is taken off the faces that carry flow (walls and tangential lids keep their values),
    in proportion to their areas, along their normals."""
    from pfem2mpi.expr import evaluate_at
    vals = [vectors(np.stack([evaluate_at(e, mid, t) for e in exprs], axis=1))
            for _, exprs, mid, _ in patches]
    if not balance:
        return vals
    normal = [S / np.linalg.norm(S, axis=1)[:, None] for _, _, _, S in patches]
    vmax = max(float(np.abs(v).max()) for v in vals)
    crossed = [np.abs((v * n).sum(axis=1)) > 1e-9 * vmax for v, n in zip(vals, normal)]
    flux = sum(float((v * S).sum()) for v, (_, _, _, S) in zip(vals, patches))
    area = sum(float(np.linalg.norm(S[c], axis=1).sum()) for c, (_, _, _, S) in zip(crossed, patches))
    if area == 0.0:
        return vals
    return [v - (flux / area) * n * c[:, None] for v, n, c in zip(vals, normal, crossed)]


def mapped_velocities(out, patches, end, dz, balance):
    """The U entries of the velocity boundaries [(name, exprs, mid, S)] when one of them depends
    on t: their values at the face centres mid (2D: z = dz / 2) at MAPPED_SAMPLES + 1 times in
    [0, end] (velocity_values), in constant/boundaryData/<name> (timeVaryingMappedFixedValue)."""
    def raw(path, v):                  # a bare list: these files have no FoamFile header
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with open(path, "w") as f:
            f.write(vec_rows(v) + "\n")
    for name, _, mid, _ in patches:
        pts = np.column_stack([mid, np.full(len(mid), 0.5 * dz)]) if mid.shape[1] == 2 else mid
        raw(os.path.join(out, "constant", "boundaryData", name, "points"), pts)
    for t in np.linspace(0.0, end, MAPPED_SAMPLES + 1):
        for v, (name, _, _, _) in zip(velocity_values(patches, t, balance), patches):
            raw(os.path.join(out, "constant", "boundaryData", name, f"{t:.10g}", "U"), v)
    return {name: (f"    {name}\n    {{\n        type timeVaryingMappedFixedValue;\n"
                   f"        mapMethod nearest;\n        offset (0 0 0);\n        setAverage off;\n    }}")
            for name, _, _, _ in patches}


def function_objects(case, d, dz):
    """forceCoeffs on the case's force boundaries (reference area D dz in 2D, the case's
    forces.reference_area in 3D), probes of p at its pressure_points (z = dz / 2 in 2D)."""
    rho = case["fluid"]["density"]
    fc = case["forces"]
    lref, uref = fc["reference_length"], fc["reference_velocity"]
    aref = lref * dz if d == 2 else fc["reference_area"]
    text = ""
    for b in fc["boundaries"]:
        text += f"""    coeffs_{b}
    {{
        type forceCoeffs; libs ("libforces.so"); writeControl timeStep; writeInterval 1;
        patches ({b}); rho rhoInf; rhoInf {rho}; liftDir (0 1 0); dragDir (1 0 0);
        CofR (0 0 0); pitchAxis (0 0 1); magUInf {uref}; lRef {lref}; Aref {aref!r};
    }}
"""
    if fc["pressure_points"]:
        pts = vectors(np.array(fc["pressure_points"], dtype=float))
        if d == 2:
            pts[:, 2] = 0.5 * dz
        locs = " ".join(f"({x!r} {y!r} {z!r})" for x, y, z in pts)
        text += f"""    probes
    {{
        type probes; libs ("libsampling.so"); writeControl timeStep; writeInterval 1;
        fields (p); interpolationScheme cellPoint; probeLocations ({locs});
    }}
"""
    return text


def read_probes(out):
    """(t, p (n_t, n_points)) of the probes function object (kinematic p), or None."""
    base = os.path.join(out, "postProcessing", "probes")
    if not os.path.isdir(base):
        return None
    t, p = [], []
    for tdir in sorted(os.listdir(base), key=float):
        with open(os.path.join(base, tdir, "p")) as f:
            for line in f:
                if not line.startswith("#") and line.strip():
                    v = [float(x) for x in line.split()]
                    t.append(v[0])
                    p.append(v[1:])
    return np.array(t), np.array(p)


def read_coefficients(out, boundary):
    """(t, cd, cl) from forceCoeffs' coefficient.dat (all time directories, in order)."""
    base = os.path.join(out, "postProcessing", f"coeffs_{boundary}")
    rows = []
    for tdir in sorted(os.listdir(base), key=float):
        for name in ("coefficient.dat", "forceCoeffs.dat"):
            p = os.path.join(base, tdir, name)
            if os.path.exists(p):
                header = None
                with open(p) as f:
                    for line in f:
                        if line.startswith("#"):
                            header = line[1:].split()
                            continue
                        rows.append(dict(zip(header, map(float, line.split()))))
    t = np.array([r["Time"] for r in rows])
    return t, np.array([r["Cd"] for r in rows]), np.array([r["Cl"] for r in rows])


def foam_velocity(fdir, ranks):
    """icoFoam's last cell velocities (Nc, 3) in the mesh's cell order (reconstructed from the
    processor directories after a parallel run) and their time."""
    if ranks > 1:
        foam("reconstructPar -latestTime", fdir, os.path.join(fdir, "reconstructPar.log"))
    times = [x for x in os.listdir(fdir) if re.fullmatch(r"[0-9.eE+-]+", x) and float(x) > 0]
    last = max(times, key=float)
    text = open(os.path.join(fdir, last, "U")).read()
    body = text[text.index("internalField"):]
    n = int(body.split("List<vector>")[1].split()[0])
    vals = re.findall(r"\(([^()]*)\)", body[body.index("(", body.index("List<vector>")) + 1:])[:n]
    return np.array([[float(v) for v in r.split()] for r in vals]), float(last)


def courant_history(log):
    """(t, mean, max Courant number) of every icoFoam step, from its log."""
    text = open(log).read()
    t = [float(m) for m in re.findall(r"^Time = (\S+)", text, re.M)]
    co = np.array(re.findall(r"Courant Number mean: (\S+) max: (\S+)", text), dtype=float)
    n = min(len(t), len(co))
    return np.array(t[:n]), co[:n, 0], co[:n, 1]


def compare_fields(gm, fdir, pdir, ranks, uref, t_from, tol):
    """Cases without forces: the final velocity fields against each other (pfem2mpi's P1 field at
    the cell centroids, where a tetrahedron's P1 value is the mean of its vertices', against
    icoFoam's cell values; volume-weighted rms and max of the difference over uref), and when
    each code's mean Courant / CFL number settles (within tol of its mean over t >= t_from)."""
    from pfem2mpi import simplex
    from pfem2mpi.io import read_fields
    uf, tf = foam_velocity(fdir, ranks)
    pf = read_fields(pdir)
    up = vectors(pf["velocity"][gm.cells].mean(axis=1))
    w = np.abs(simplex.signed_measure(gm.points[gm.cells]))
    du = np.linalg.norm(up - uf, axis=1)
    t_co, co, _ = courant_history(os.path.join(os.path.dirname(fdir), "icoFoam.log"))
    steps = np.genfromtxt(os.path.join(pdir, "steps.csv"), delimiter=",", names=True)
    return {"time": [pf["time"], tf],
            "velocity_difference_rms": float(np.sqrt((w * du ** 2).sum() / w.sum()) / uref),
            "velocity_difference_max": float(du.max() / uref),
            "speed_rms": [float(np.sqrt((w * (up ** 2).sum(1)).sum() / w.sum()) / uref),
                          float(np.sqrt((w * (uf ** 2).sum(1)).sum() / w.sum()) / uref)],
            "settled": [settled(steps["time"], steps["cfl_mean"], t_from, tol),
                        settled(t_co, co, t_from, tol)]}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("case")
    ap.add_argument("--ranks", type=int, default=2)
    ap.add_argument("--end", type=float, default=None, help="simulated time (default: the case's)")
    ap.add_argument("--co", type=float, default=1.0, help="target max Courant number of icoFoam")
    ap.add_argument("--dt", type=float, default=None, help="icoFoam's dt (default: from --co)")
    ap.add_argument("--non-orth", type=int, default=None,
                    help="icoFoam's nNonOrthogonalCorrectors (default: 0 for the prisms of a 2D "
                         "mesh, 1 for tetrahedra, which are far from orthogonal: max 65-69 "
                         "degrees on the shipped 3D meshes)")
    ap.add_argument("--settle", type=float, default=0.005,
                    help="steady cases: report when c_D (and Delta p) stay within this fraction "
                         "of their final mean")
    ap.add_argument("--pfem2", default=None, help="an existing pfem2mpi run directory to compare")
    ap.add_argument("--set", action="append", default=[], help="case overrides (both codes)")
    ap.add_argument("--out", default=None)
    ap.add_argument("--exact", default=None,
                    help="a solution of jobs/verify.py (the case written by it): both codes' final "
                         "velocity against it (relative L2 over the cells)")
    ap.add_argument("--reuse-foam", action="store_true",
                    help="keep the icoFoam run already in --out (compare a new pfem2mpi run)")
    a = ap.parse_args()
    if not foam_available():
        print("icoFoam not found: install OpenFOAM with `sudo apt-get install openfoam` "
              "(Debian's OpenFOAM v1912). Skipping the comparison.")
        return 0

    from pfem2mpi.config import load_case
    from pfem2mpi.forces import statistics
    from pfem2mpi import simplex
    from pfem2mpi.mesh import mesh_source, read_gmsh
    case = load_case(a.case, a.set)
    name = case["name"]
    out = a.out or os.path.join(ROOT, "results", f"icofoam_{name}")
    os.makedirs(out, exist_ok=True)
    end = a.end or case["time"]["end"]
    gm = read_gmsh(mesh_source(case), case["mesh"]["size_factor"])
    d = gm.dim
    h = (math.factorial(d) * np.abs(simplex.signed_measure(gm.points[gm.cells]))) ** (1.0 / d)
    fc = case["forces"]
    # the largest speed in the flow: about 1.5 times the largest boundary speed (DFG: 2.2 / 1.5)
    from pfem2mpi.expr import evaluate_at
    ub = max(float(np.abs(evaluate_at(e, gm.points, 0.0)).max())
             for bc in case["boundary"].values() if "velocity" in bc for e in bc["velocity"])
    dt = a.dt or a.co * COURANT_H[d] * float(h.min()) / (1.5 * max(ub, fc["reference_velocity"]))
    dt = float(f"{dt:.2g}")
    fdir = os.path.join(out, "foam")
    log = os.path.join(out, "icoFoam.log")
    if a.reuse_foam:
        with open(os.path.join(out, "compare.json")) as f:
            old = json.load(f)["icoFoam"]
        dt, foam_wall = old["dt"], old["wall_time"]
        print(f"icoFoam: the run in {fdir} (dt {dt:g}, {foam_wall:.1f} s)", flush=True)
    else:
        shutil.rmtree(fdir, ignore_errors=True)
        non_orth = a.non_orth if a.non_orth is not None else (0 if d == 2 else 1)
        foam_case(case, gm, fdir, dt, end, a.ranks, non_orth)
        foam("checkMesh", fdir, os.path.join(out, "checkMesh.log"))
        if a.ranks > 1:
            foam("decomposePar -force", fdir, os.path.join(out, "decomposePar.log"))
            cmd = f"mpirun -np {a.ranks} icoFoam -parallel"
        else:
            cmd = "icoFoam"
        print(f"icoFoam: {len(gm.cells)} {'prisms' if d == 2 else 'tetrahedra'}, dt {dt:g}, t = 0 .. {end:g}, {a.ranks} rank(s)",
              flush=True)
        foam_wall = foam(cmd, fdir, log)
    co = courant_history(log)[2]
    co_max = float(co.max()) if len(co) else float("nan")

    if a.pfem2:
        pdir = a.pfem2
    else:
        pdir = os.path.join(out, "pfem2mpi")
        sets = sum((["--set", s] for s in a.set), []) + ["--set", f"time.end={end!r}"]
        print(f"pfem2mpi: {a.ranks} rank(s), dt {case['time']['dt']:g}", flush=True)
        subprocess.run(["mpirun", "-n", str(a.ranks), sys.executable, "-m", "pfem2mpi", a.case,
                        "--out", pdir, "--overwrite", "--quiet"] + sets, cwd=ROOT, check=True,
                       env=dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1"))
    with open(os.path.join(pdir, "summary.json")) as f:
        ps = json.load(f)

    result = {"case": name, "ranks": a.ranks, "cells": len(gm.cells), "end": end,
              "cell_kind": "triangles / prisms" if d == 2 else "tetrahedra",
              "date": time.strftime("%Y-%m-%d"), "reference": case.get("reference", {}),
              "icoFoam": {"dt": dt, "max_courant": co_max, "wall_time": foam_wall,
                          "seconds_per_simulated_second": foam_wall / end},
              "pfem2mpi": {"dt": ps["dt"], "max_cfl": ps["cfl_max"], "wall_time": ps["wall_time"],
                           "loop_time": ps["loop_time"],
                           "seconds_per_simulated_second": ps["wall_time"] / ps["time"]}}
    for b in fc["boundaries"]:
        t, cd, cl = read_coefficients(fdir, b)
        st = statistics(list(t), list(cd), list(cl), fc["average_from"], fc["reference_velocity"],
                        fc["reference_length"], fc["smooth_time"] or None)
        result["icoFoam"][b] = st
        result["pfem2mpi"][b] = ps["forces"][b]
        pf = np.genfromtxt(os.path.join(pdir, f"forces_{b}.csv"), delimiter=",", names=True)
        result["pfem2mpi"][b]["settled"] = settled(pf["time"], pf["cd"], fc["average_from"], a.settle)
        result["icoFoam"][b]["settled"] = settled(t, cd, fc["average_from"], a.settle)
    if not fc["boundaries"]:
        t_from = fc["average_from"] or 0.8 * end
        result["fields"] = compare_fields(gm, fdir, pdir, a.ranks, ub, t_from, a.settle)
    probes = read_probes(fdir)
    if probes is not None and ps.get("delta_p"):
        t, p = probes
        dp = case["fluid"]["density"] * (p[:, 0] - p[:, -1])
        sel = t >= fc["average_from"]
        result["icoFoam"]["delta_p"] = {"mean": float(dp[sel].mean()),
                                        "settled": settled(t, dp, fc["average_from"], a.settle)}
        pp = np.genfromtxt(os.path.join(pdir, "pressure.csv"), delimiter=",", names=True)
        result["pfem2mpi"]["delta_p"] = dict(ps["delta_p"], settled=settled(
            pp["time"], pp["dp"], fc["average_from"], a.settle))
    if a.exact:
        result["exact"] = exact_errors(a.exact, gm, fdir, pdir, a.ranks, case)
    result["speed_ratio"] = (result["icoFoam"]["seconds_per_simulated_second"]
                             / result["pfem2mpi"]["seconds_per_simulated_second"])
    with open(os.path.join(out, "compare.json"), "w") as f:
        json.dump(result, f, indent=2)
    md = table(result, fc["boundaries"])
    with open(os.path.join(out, "compare.md"), "w") as f:
        f.write(md + "\n")
    print(md)
    return 0


def exact_errors(name, gm, fdir, pdir, ranks, case):
    """Relative L2 velocity error of both codes' final fields against jobs/verify.py's exact
    solution `name`, over the cells (volume weights, at the centroids: pfem2mpi's P1 value there
    is the mean of the vertices'); pfem2mpi's nodal error (verify.errors) too."""
    from pfem2mpi import simplex
    from pfem2mpi.expr import evaluate_at
    from pfem2mpi.io import read_fields
    sys.path.insert(0, os.path.join(ROOT, "jobs"))
    import verify
    sol = verify.SOLUTIONS[name]
    d = gm.dim
    cc = gm.points[gm.cells].mean(axis=1)
    w = np.abs(simplex.signed_measure(gm.points[gm.cells]))

    def l2(u, t):
        ue = np.stack([evaluate_at(e, cc, t) for e in sol["vel"]], axis=1)
        return float(np.sqrt((w * ((u - ue) ** 2).sum(1)).sum() / (w * (ue ** 2).sum(1)).sum()))

    uf, tf = foam_velocity(fdir, ranks)
    pf = read_fields(pdir)
    nodal = verify.errors(sol, pf, case["mesh"]["params"]["size"])
    return {"solution": name, "time": [pf["time"], tf],
            "l2_cells": [l2(pf["velocity"][gm.cells].mean(axis=1), pf["time"]), l2(uf[:, :d], tf)],
            "l2_nodes_pfem2mpi": nodal["l2"]}


def settled(t, v, t_from, tol):
    """The first time after which v stays within tol (relative) of its mean over t >= t_from."""
    t, v = np.asarray(t), np.asarray(v)
    target = v[t >= t_from].mean()
    off = np.flatnonzero(np.abs(v - target) > tol * abs(target))
    return float(t[0]) if not len(off) else float(t[min(off[-1] + 1, len(t) - 1)])


def table(r, bodies):
    ref = r["reference"]
    P, F = r["pfem2mpi"], r["icoFoam"]

    def cell(v, k):
        if v is None:
            return "-"
        x = ref.get(k)
        if isinstance(x, list):
            c = 0.5 * (x[0] + x[1])
            return f"{v:.4f} ({100 * (v - c) / c:+.1f}%)"
        if isinstance(x, (int, float)):
            return f"{v:.4f} ({100 * (v - x) / x:+.1f}%)"
        return f"{v:.4f}"

    lines = [f"{r['case']}: {r['cells']} {r['cell_kind']}, {r['ranks']} rank(s), t = 0 .. {r['end']:g}, "
             f"{r['date']}", "",
             "| | reference | pfem2mpi | icoFoam |", "|---|---|---|---|",
             f"| dt | | {P['dt']:g} | {F['dt']:g} |",
             f"| max CFL / Courant | | {P['max_cfl']:.2f} | {F['max_courant']:.2f} |",
             f"| wall time per simulated second (s) | | {P['seconds_per_simulated_second']:.1f} | "
             f"{F['seconds_per_simulated_second']:.1f} |"]
    for b in bodies:
        for k in ("cd_mean", "cd_max", "cd_amplitude", "cl_mean", "cl_max", "cl_amplitude",
                  "strouhal"):
            refv = ref.get(k, "")
            if P[b].get(k) is not None or F[b].get(k) is not None:
                lines.append(f"| {b}: {k} | {refv} | {cell(P[b].get(k), k)} | {cell(F[b].get(k), k)} |")
        if "settled" in F[b]:
            lines.append(f"| {b}: c_D settled at t | | {P[b]['settled']:g} | {F[b]['settled']:g} |")
    if "delta_p" in F:
        lines.append(f"| delta_p | {ref.get('delta_p', '')} | {cell(P['delta_p']['mean'], 'delta_p')} | "
                     f"{cell(F['delta_p']['mean'], 'delta_p')} |")
        lines.append(f"| delta_p settled at t | | {P['delta_p']['settled']:g} | "
                     f"{F['delta_p']['settled']:g} |")
    if "fields" in r:
        f = r["fields"]
        lines += [f"| rms speed / U at t = {f['time'][0]:g} | | {f['speed_rms'][0]:.4f} | {f['speed_rms'][1]:.4f} |",
                  f"| mean CFL / Courant settled at t | | {f['settled'][0]:g} | {f['settled'][1]:g} |",
                  "", f"velocity difference pfem2mpi - icoFoam over the cells (volume-weighted rms, "
                      f"max) / U: {f['velocity_difference_rms']:.4f}, {f['velocity_difference_max']:.4f}"]
    if "exact" in r:
        e = r["exact"]
        lines.insert(lines.index("|---|---|---|---|") + 4,
                     f"| L2 velocity error against {e['solution']} at t = {e['time'][0]:g} (cells) | | "
                     f"{e['l2_cells'][0]:.3e} (nodes {e['l2_nodes_pfem2mpi']:.3e}) | {e['l2_cells'][1]:.3e} |")
    lines += ["", f"speed ratio (icoFoam time / pfem2mpi time per simulated second): "
                  f"{r['speed_ratio']:.2f}"]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
