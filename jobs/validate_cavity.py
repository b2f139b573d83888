"""Lid-driven cavity against Ghia, Ghia & Shin (1982): centre-line velocities at steady state.

    .venv/bin/python jobs/validate_cavity.py [--re 100 1000] [--ranks 2]

Runs cases/cavity_re<Re>.toml, samples u on x = 0.5 and v on y = 0.5 at Ghia's points and prints
the maximum deviations and a table; writes results/cavity/table.md and a plot.
"""
import argparse
import csv
import json
import os
import subprocess
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from pfem2mpi.io import probe, read_fields  # noqa: E402

DATA = os.path.join(ROOT, "tests", "data", "ghia1982.csv")


def ghia(re):
    rows = [r for r in csv.DictReader(open(DATA)) if r["Re"] == str(re)]
    u = np.array([(float(r["coordinate"]), float(r["value"])) for r in rows if r["line"] == "u_vertical"])
    v = np.array([(float(r["coordinate"]), float(r["value"])) for r in rows if r["line"] == "v_horizontal"])
    return u, v


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--re", type=int, nargs="+", default=[100, 1000])
    ap.add_argument("--ranks", type=int, default=2)
    ap.add_argument("--out", default=os.path.join(ROOT, "results", "cavity"))
    ap.add_argument("--set", action="append", default=[])
    a = ap.parse_args()
    lines = ["| Re | cells | dt | max CFL | max abs(u - Ghia) | max abs(v - Ghia) | wall time s |", "|---|---|---|---|---|---|---|"]
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 2, figsize=(10, 4.5))
    for re in a.re:
        out = os.path.join(a.out, f"re{re}")
        cmd = ["mpirun", "-n", str(a.ranks), sys.executable, "-m", "pfem2mpi",
               os.path.join(ROOT, "cases", f"cavity_re{re}.toml"), "--out", out, "--overwrite", "--quiet"]
        for s in a.set:
            cmd += ["--set", s]
        # os.environ, not the inherited environment: importing pfem2mpi made this process an MPI
        # singleton, and an mpirun started with its environment exits 1 without a word
        subprocess.run(cmd, check=True, env=dict(os.environ))
        f = read_fields(out)
        s = json.load(open(os.path.join(out, "summary.json")))
        u, v = ghia(re)
        pu, _ = probe(f, np.stack([np.full(len(u), 0.5), u[:, 0]], 1))
        pv, _ = probe(f, np.stack([v[:, 0], np.full(len(v), 0.5)], 1))
        du, dv = np.abs(pu[:, 0] - u[:, 1]).max(), np.abs(pv[:, 1] - v[:, 1]).max()
        lines.append(f"| {re} | {s['cells']} | {s['dt']} | {s['cfl_max']:.2f} | {du:.4f} | {dv:.4f} | {s['wall_time']:.0f} |")
        y = np.linspace(0, 1, 201)
        lu, _ = probe(f, np.stack([np.full_like(y, 0.5), y], 1))
        lv, _ = probe(f, np.stack([y, np.full_like(y, 0.5)], 1))
        ax[0].plot(lu[:, 0], y, label=f"pfem2mpi Re {re}")
        ax[0].plot(u[:, 1], u[:, 0], "o", mfc="none", label=f"Ghia Re {re}")
        ax[1].plot(y, lv[:, 1], label=f"pfem2mpi Re {re}")
        ax[1].plot(v[:, 0], v[:, 1], "o", mfc="none", label=f"Ghia Re {re}")
    ax[0].set_xlabel("u(0.5, y)")
    ax[0].set_ylabel("y")
    ax[1].set_xlabel("x")
    ax[1].set_ylabel("v(x, 0.5)")
    ax[0].legend(fontsize=8)
    fig.tight_layout()
    os.makedirs(a.out, exist_ok=True)
    fig.savefig(os.path.join(a.out, "cavity.png"), dpi=100)
    text = "\n".join(lines)
    open(os.path.join(a.out, "table.md"), "w").write(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
