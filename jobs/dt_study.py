"""Accuracy and cost against the time step for DFG 2D-2 (max CFL about 0.5 to 10).

    .venv/bin/python jobs/dt_study.py [--ranks 2] [--dts 0.0025 0.005 0.01 0.02] [--end 6]

Runs cases/dfg_2d2.toml once per dt on the same mesh (averaging over the last 3 time units),
writes results/dt_study/table.md and prints it: max CFL, c_D max, c_L max, St, their errors
against Schafer & Turek (1996) (centre of the published intervals), wall time per simulated second.
"""
import argparse
import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from pfem2mpi.forces import statistics  # noqa: E402
from pfem2mpi.io import read_forces  # noqa: E402
REF = {"cd_max": 3.23, "cl_max": 1.00, "strouhal": 0.300}
BOUND = {"cd_max": 3.0, "cl_max": 10.0, "strouhal": 3.0}   # the core issue's bounds, percent


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--ranks", type=int, default=2)
    ap.add_argument("--dts", type=float, nargs="+", default=[0.000667, 0.0025, 0.005, 0.01, 0.02])
    ap.add_argument("--end", type=float, default=6.0)
    ap.add_argument("--out", default=os.path.join(ROOT, "results", "dt_study"))
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--reuse", action="store_true",
                    help="do not rerun a dt whose run directory is complete; recompute its statistics")
    a = ap.parse_args()
    rows = []
    for dt in a.dts:
        out = os.path.join(a.out, f"dt_{dt:g}")
        cmd = ["mpirun", "-n", str(a.ranks), sys.executable, "-m", "pfem2mpi",
               os.path.join(ROOT, "cases", "dfg_2d2.toml"), "--out", out, "--overwrite", "--quiet",
               "--set", f"time.dt={dt}", "--set", f"time.end={a.end}",
               "--set", f"forces.average_from={a.end - 3}"]
        for s in a.set:
            cmd += ["--set", s]
        if not (a.reuse and os.path.exists(os.path.join(out, "summary.json"))):
            # os.environ, not the inherited environment: importing pfem2mpi made this process an MPI
            # singleton, and an mpirun started with its environment exits 1 without a word
            subprocess.run(cmd, check=True, env=dict(os.environ))
        s = json.load(open(os.path.join(out, "summary.json")))
        h = read_forces(os.path.join(out, "forces_cylinder.csv"))
        f = statistics(h["time"], h["cd"], h["cl"], a.end - 3, 1.0, 0.1)
        rows.append((dt, s, f))
    lines = ["| dt | max CFL | mean CFL | c_D max | c_L max | St | err c_D max | err c_L max | err St "
             "| wall s per simulated s |", "|" + "---|" * 10]
    for dt, s, f in rows:
        err = {k: (100 * (f[k] - REF[k]) / REF[k] if f.get(k) is not None else float("nan")) for k in REF}
        ok = {k: ("" if abs(err[k]) <= BOUND[k] else " x") for k in REF}
        lines.append(f"| {dt:g} | {s['cfl_max']:.2f} | {s['cfl_mean']:.2f} | {f['cd_max']:.4f} | "
                     f"{f['cl_max']:.4f} | {f['strouhal'] or float('nan'):.4f} | "
                     f"{err['cd_max']:+.1f}%{ok['cd_max']} | {err['cl_max']:+.1f}%{ok['cl_max']} | "
                     f"{err['strouhal']:+.1f}%{ok['strouhal']} | {s['loop_time'] / s['time']:.1f} |")
    lines.append(f"\n{rows[0][1]['cells']} cells, {rows[0][1]['nodes']} nodes, {a.ranks} ranks; "
                 "x: outside the bound (3% c_D max, 10% c_L max, 3% St)")
    text = "\n".join(lines)
    os.makedirs(a.out, exist_ok=True)
    with open(os.path.join(a.out, "table.md"), "w") as fh:
        fh.write(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
