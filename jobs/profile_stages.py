"""Cost of a step and of each stage (I-X) on a DFG 2D-2 mesh of about 40k nodes.

    .venv/bin/python jobs/profile_stages.py [--ranks 1 2] [--steps 100]

Runs from rest (the cost per step is set by the mesh and the particle count, not the flow
state).  Numba kernels are compiled before timing (the solver's warm-up).  Prints a markdown table of seconds per step per stage for each rank count
and the parallel efficiency; writes results/profile/table.md.
"""
import argparse
import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MESH = ["--set", "mesh.params.size=0.0068", "--set", "mesh.params.cylinder_size=0.0025",
        "--set", "mesh.params.wake_size=0.0045"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--ranks", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--dt", type=float, default=0.005)
    ap.add_argument("--out", default=os.path.join(ROOT, "results", "profile"))
    a = ap.parse_args()
    res = {}
    for n in a.ranks:
        out = os.path.join(a.out, f"n{n}")
        subprocess.run(["mpirun", "-n", str(n), sys.executable, "-m", "pfem2mpi",
                        os.path.join(ROOT, "cases", "dfg_2d2.toml"), "--out", out, "--quiet",
                        "--steps", str(a.steps), "--set", f"time.dt={a.dt}"] + MESH, check=True)
        res[n] = json.load(open(os.path.join(out, "summary.json")))
    s0 = res[a.ranks[0]]
    stages = list(s0["seconds_per_stage"])
    head = "| stage | " + " | ".join(f"{n} rank(s) s/step" for n in a.ranks) + " | " + \
        " | ".join(f"efficiency {n}" for n in a.ranks[1:]) + " |"
    lines = [head, "|" + "---|" * (1 + 2 * len(a.ranks) - 1)]
    for st in stages + ["total"]:
        t = {n: (res[n]["seconds_per_stage"][st] if st != "total" else res[n]["loop_time"]) / res[n]["steps"]
             for n in a.ranks}
        eff = [f"{100 * t[a.ranks[0]] * a.ranks[0] / (t[n] * n):.0f}%" if t[n] > 0 else "-" for n in a.ranks[1:]]
        lines.append(f"| {st} | " + " | ".join(f"{t[n]:.4f}" for n in a.ranks) + " | " + " | ".join(eff) + " |")
    sub = {n: res[n]["substeps_per_second_per_core"] / 1e6 for n in a.ranks}
    lines.append(f"\n{s0['cells']} cells, {s0['nodes']} nodes, {s0['particles']} particles, dt {a.dt}, "
                 f"max CFL {s0['cfl_max']:.2f}, {a.steps} steps; streamline sub-steps per second per core "
                 "(millions): " + ", ".join(f"{n} rank(s) {sub[n]:.1f}" for n in a.ranks))
    text = "\n".join(lines)
    os.makedirs(a.out, exist_ok=True)
    open(os.path.join(a.out, "table.md"), "w").write(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
