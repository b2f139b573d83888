"""Verification against exact Navier-Stokes solutions: error tables and observed orders.

    .venv/bin/python jobs/verify.py kovasznay --hs 0.1 0.05 0.025 0.0125 --cfl 2
    .venv/bin/python jobs/verify.py kovasznay --hs 0.0125 --cfls 1 2 8
    .venv/bin/python jobs/verify.py taylor_green --hs 0.1 0.05 0.025 --cfl 2
    .venv/bin/python jobs/verify.py ethier_steinman --hs 0.25 0.125 0.0625 --cfl 2

Each run imposes the exact velocity on the whole boundary (which the fluid both enters and
leaves), starts from the exact field and runs to the solution's end time on a uniform
`rectangle` mesh (3D: a `box` of tetrahedra), with dt = cfl * h / U_max.  Printed per run: h, dt, max CFL (measured), the
relative L2 velocity error (nodal, lumped-mass weights), the max nodal error, the rms error of
the nodes within four cells of the boundary and of the rest, the observed order between
successive meshes, and the wall time.  `--set` passes case overrides (e.g. the scheme);
`--out` keeps the runs; the table also goes to OUT/<solution>.md.
"""
import argparse
import json
import math
import os
import subprocess
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from pfem2mpi.expr import evaluate_at  # noqa: E402
from pfem2mpi.io import read_fields  # noqa: E402
from pfem2mpi.simplex import cell_geometry  # noqa: E402

# Kovasznay (1948), Re = 40: lambda = Re/2 - sqrt(Re^2/4 + 4 pi^2)
LAM = 20.0 - math.sqrt(400.0 + 4.0 * math.pi ** 2)
# a Taylor-Green vortex of amplitude A carried by the uniform flow (U, V), decaying as
# exp(-2 nu k^2 t): fluid enters and leaves through every side
TG = dict(A=1.5, U=1.0, V=0.5, k=2 * math.pi, nu=0.01)
_X, _Y = "(x - {U}*t)".format(**TG), "(y - {V}*t)".format(**TG)
_F = "exp(-2*{nu}*{k}**2*t)".format(**TG)

# Ethier & Steinman (1994), "Exact fully 3D Navier-Stokes solutions for benchmarking", Int. J.
# Numer. Meth. Fluids 19, 369-375: a Beltrami flow (the advection is a gradient, balanced by
# the pressure) on [-1, 1]^3, a = pi/4, d = pi/2, decaying as exp(-nu d^2 t); the fluid enters
# and leaves through every face
ES = dict(a=math.pi / 4, d=math.pi / 2, nu=0.1)
_A, _D = repr(ES["a"]), repr(ES["d"])
_G = f"exp(-{ES['nu']!r}*{ES['d'] ** 2!r}*t)"


def _es(x, y, z):
    """One velocity component of Ethier-Steinman; the others by the cyclic x -> y -> z."""
    return f"-{_A}*(exp({_A}*{x})*sin({_A}*{y} + {_D}*{z}) + exp({_A}*{z})*cos({_A}*{x} + {_D}*{y}))*{_G}"


def _es_p():
    terms = [f"exp(2*{_A}*{c})" for c in "xyz"]
    for x, y, z in ("xyz", "yzx", "zxy"):
        terms.append(f"2*sin({_A}*{x} + {_D}*{y})*cos({_A}*{z} + {_D}*{x})*exp({_A}*({y} + {z}))")
    return f"-{ES['a'] ** 2 / 2!r}*({' + '.join(terms)})*{_G}**2"


SOLUTIONS = {
    "kovasznay": dict(
        box=(-0.5, 1.0, -0.5, 1.5), nu=1.0 / 40.0, end=3.0, umax=2.6,
        vel=(f"1 - exp({LAM!r}*x)*cos(2*pi*y)", f"{LAM / (2 * math.pi)!r}*exp({LAM!r}*x)*sin(2*pi*y)"),
        p=f"0.5*(1 - exp({2 * LAM!r}*x))"),
    "taylor_green": dict(
        box=(0.0, 1.0, 0.0, 1.0), nu=TG["nu"], end=1.0, umax=TG["A"] + math.hypot(TG["U"], TG["V"]),
        vel=(f"{TG['U']} - {TG['A']}*cos({TG['k']!r}*{_X})*sin({TG['k']!r}*{_Y})*{_F}",
             f"{TG['V']} + {TG['A']}*sin({TG['k']!r}*{_X})*cos({TG['k']!r}*{_Y})*{_F}"),
        p=f"-{TG['A'] ** 2 / 4!r}*(cos({2 * TG['k']!r}*{_X}) + cos({2 * TG['k']!r}*{_Y}))*{_F}**2"),
    # 3D: max |u| 3.49 at t = 0 (at a corner)
    "ethier_steinman": dict(
        box=(-1.0, 1.0, -1.0, 1.0, -1.0, 1.0), nu=ES["nu"], end=2.0, umax=3.49,
        vel=(_es("x", "y", "z"), _es("y", "z", "x"), _es("z", "x", "y")), p=_es_p()),
}
# the generator and the names of the box's sides, by dimension
SIDES = {2: ("rectangle", ("left", "right", "bottom", "top")),
         3: ("box", ("left", "right", "bottom", "top", "back", "front"))}


def case_text(sol, h, dt):
    d = len(sol["vel"])
    generator, sides = SIDES[d]
    bounds = ", ".join(f"{c}{k} = {v}" for (c, k), v in
                       zip([(c, k) for c in "xyz"[:d] for k in (0, 1)], sol["box"]))
    vel = "velocity = [" + ", ".join(f'"{u}"' for u in sol["vel"]) + "]"
    bcs = "".join(f"[boundary.{b}]\n{vel}\n" for b in sides)
    return (f'[mesh]\ngenerator = "{generator}"\n'
            f"params = {{ size = {h!r}, {bounds} }}\n"
            f"[fluid]\ndensity = 1.0\nviscosity = {sol['nu']!r}\n"
            f"[time]\ndt = {dt!r}\nend = {sol['end']!r}\n"
            f'[initial]\n{vel}\npressure = "{sol["p"]}"\n[output]\nplot = false\nprogress_every = 100000\n'
            f"[checkpoint]\nat_end = false\n" + bcs)


def errors(sol, fields, h):
    """Relative L2 (lumped-mass weights) and max nodal velocity error; rms of the nodes within
    4 h of the boundary and of the others."""
    x, c = fields["points"], fields["cells"]
    d = x.shape[1]
    measure = cell_geometry(x, c)[0]
    w = np.zeros(len(x))
    np.add.at(w, c.ravel(), np.repeat(measure / (d + 1), d + 1))
    exact = np.stack([evaluate_at(u, x, fields["time"]) for u in sol["vel"]], axis=1)
    e2 = ((fields["velocity"] - exact) ** 2).sum(axis=1)
    lo, hi = np.array(sol["box"][0::2]), np.array(sol["box"][1::2])
    dist = np.minimum((x - lo).min(axis=1), (hi - x).min(axis=1))
    near = dist <= 4.0 * h + 1e-12
    return {"l2": math.sqrt((w * e2).sum() / (w * (exact ** 2).sum(axis=1)).sum()),
            "max": float(np.sqrt(e2.max())),
            "rms_boundary": float(np.sqrt(e2[near].mean())),
            "rms_interior": float(np.sqrt(e2[~near].mean())) if (~near).any() else float("nan")}


def run_one(name, h, cfl, ranks, out, sets, env=None):
    """One run of solution `name` on a mesh of size h at dt = cfl h / U_max; its row."""
    sol = SOLUTIONS[name]
    dt = cfl * h / sol["umax"]
    d = os.path.join(out, f"{name}_h{h:g}_cfl{cfl:g}")
    os.makedirs(d, exist_ok=True)
    path = os.path.join(d, "case.in.toml")
    with open(path, "w") as f:
        f.write(case_text(sol, h, dt))
    env = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
               OMPI_MCA_rmaps_base_oversubscribe="1", **(env or {}))
    cmd = ["mpirun", "-n", str(ranks), sys.executable, "-m", "pfem2mpi", path, "--out", d, "--overwrite",
           "--quiet"] + [a for s in sets for a in ("--set", s)]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"verify: {' '.join(cmd)} failed ({r.returncode}):\n{r.stderr[-3000:]}")
    s = json.load(open(os.path.join(d, "summary.json")))
    row = dict(solution=name, h=h, dt=dt, cfl_max=s["cfl_max"], cells=s["cells"], wall=wall,
               **errors(sol, read_fields(d), h))
    return row


def table(rows):
    head = ("| h | dt | cells | max CFL | L2 rel | order | max | rms near boundary | rms interior "
            "| ratio | wall s |\n|---|---|---|---|---|---|---|---|---|---|---|")
    out = [head]
    for i, r in enumerate(rows):
        order = ""
        prev = [q for q in rows[:i] if q["h"] != r["h"] and abs(q["dt"] / q["h"] - r["dt"] / r["h"])
                < 1e-9 * r["dt"] / r["h"]]     # the coarser mesh at the same CFL
        if prev:
            q = prev[-1]
            order = f"{math.log(q['l2'] / r['l2']) / math.log(q['h'] / r['h']):.2f}"
        out.append(f"| {r['h']:g} | {r['dt']:.4g} | {r['cells']} | {r['cfl_max']:.2f} | "
                   f"{r['l2']:.3e} | {order} | {r['max']:.3e} | {r['rms_boundary']:.3e} | "
                   f"{r['rms_interior']:.3e} | {r['rms_boundary'] / r['rms_interior']:.2f} | "
                   f"{r['wall']:.1f} |")
    return "\n".join(out)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("solution", choices=sorted(SOLUTIONS))
    ap.add_argument("--hs", type=float, nargs="+", default=[0.1, 0.05, 0.025])
    ap.add_argument("--cfl", type=float, default=2.0, help="dt = cfl h / U_max")
    ap.add_argument("--cfls", type=float, nargs="+", help="several CFLs on each mesh (dt study)")
    ap.add_argument("--ranks", type=int, default=2)
    ap.add_argument("--out", default=os.path.join(ROOT, "results", "verify"))
    ap.add_argument("--set", action="append", default=[])
    a = ap.parse_args()
    rows = []
    for h in a.hs:
        for cfl in a.cfls or [a.cfl]:
            rows.append(run_one(a.solution, h, cfl, a.ranks, a.out, a.set))
            print(table(rows[-1:]).split("\n")[-1], flush=True)
    text = f"{a.solution} {' '.join(a.set)}\n\n" + table(rows)
    print(text)
    with open(os.path.join(a.out, f"{a.solution}.md"), "w") as f:
        f.write(text + "\n")


if __name__ == "__main__":
    main()
