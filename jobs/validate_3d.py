"""3D validation: DFG 3D-1Z on a sequence of meshes, and the lid-driven cube's centre lines.

    .venv/bin/python jobs/validate_3d.py dfg [--meshes size=0.05,cylinder_size=0.01,wake_size=0.025 ...]
                                            [--ranks 2] [--set ...]
    .venv/bin/python jobs/validate_3d.py cavity [--ranks 2] [--set ...]

dfg: runs cases/dfg_3d1z.toml once per mesh (`--meshes`: the dfg3d generator's parameters, the
case's by default), and prints the table of the README (cells, nodes,
particles, dt, max CFL, c_D, c_L, Delta p against Schafer & Turek's intervals and Braack &
Richter's values, wall time, peak memory per rank); results/dfg3d/table.md.
cavity: runs cases/cavity3d_re100.toml, plots u(0.5, y, 0.5) and v(x, 0.5, 0.5) (docs/cavity3d.png,
results/cavity3d/profiles.csv).
"""
import argparse
import json
import os
import subprocess
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from pfem2mpi.config import load_case  # noqa: E402
from pfem2mpi.io import probe, read_fields  # noqa: E402

REF = json.load(open(os.path.join(ROOT, "tests", "data", "dfg_3d1z.json")))


def run(case, out, ranks, sets):
    cmd = ["mpirun", "-n", str(ranks), sys.executable, "-m", "pfem2mpi", case, "--out", out, "--overwrite", "--quiet"]
    for s in sets:
        cmd += ["--set", s]
    # os.environ, not the inherited environment (see validate_cavity.py)
    subprocess.run(cmd, check=True, env=dict(os.environ))
    return json.load(open(os.path.join(out, "summary.json")))


def dfg(a):
    case_path = os.path.join(ROOT, "cases", "dfg_3d1z.toml")
    params = load_case(case_path)["mesh"]["params"]
    iv, rf = REF["intervals_schafer_turek_1996"], REF["reference_braack_richter_2006"]
    lines = ["| mesh sizes (far, cylinder, wake) | cells | nodes | particles | dt | max CFL | c_D | c_L | Delta p | wall s | peak MB per rank |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for spec in a.meshes or [",".join(f"{k}={v}" for k, v in params.items())]:
        p = dict(params, **{k: float(v) for k, v in (kv.split("=") for kv in spec.split(","))})
        sets = [f"mesh.params={{{', '.join(f'{k} = {v!r}' for k, v in p.items())}}}"] + a.set
        tag = "_".join(f"{v:g}" for v in p.values())
        s = run(case_path, os.path.join(a.out, f"mesh_{tag}"), a.ranks, sets)
        st = s["forces"]["cylinder"]
        cd, cl, dp = st["cd_mean"], st["cl_mean"], s["delta_p"]["mean"]

        def cell(v, key, ref_key):
            lo, hi = iv[key]
            mark = "" if lo <= v <= hi else " x"
            return f"{v:.4f} ({100 * (v - rf[ref_key]) / rf[ref_key]:+.2f}%){mark}"
        sizes = ", ".join(f"{p[k]:g}" for k in ("size", "cylinder_size", "wake_size"))
        if "cylinder_band" in p:
            sizes += f" (band {p['cylinder_band']:g})"
        lines.append(f"| {sizes} | {s['cells']} | {s['nodes']} | {s['particles']} | {s['dt']:g} | "
                     f"{s['cfl_max']:.2f} | {cell(cd, 'c_D', 'c_D')} | {cell(cl, 'c_L', 'c_L')} | "
                     f"{cell(dp, 'delta_p', 'delta_p')} | {s['wall_time']:.0f} | "
                     f"{' / '.join(f'{m:.0f}' for m in s['peak_rss_mb'])} |")
    lines.append(f"\n{a.ranks} ranks; in brackets: against Braack & Richter (2006) c_D {rf['c_D']}, c_L "
                 f"{rf['c_L']}, Delta p {rf['delta_p']}; x: outside Schafer & Turek's interval")
    return lines


def cavity(a):
    out = os.path.join(a.out, "run")
    s = run(os.path.join(ROOT, "cases", "cavity3d_re100.toml"), out, a.ranks, a.set)
    f = read_fields(out)
    y = np.linspace(0, 1, 101)
    half = np.full_like(y, 0.5)
    u, _ = probe(f, np.stack([half, y, half], 1))
    v, _ = probe(f, np.stack([y, half, half], 1))
    np.savetxt(os.path.join(a.out, "profiles.csv"), np.stack([y, u[:, 0], v[:, 1]], 1), delimiter=",",
               header="s,u(0.5,s,0.5),v(s,0.5,0.5)", comments="")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 2, figsize=(10, 4.5))
    ax[0].plot(u[:, 0], y)
    ax[0].set_xlabel("u(0.5, y, 0.5)")
    ax[0].set_ylabel("y")
    ax[1].plot(y, v[:, 1])
    ax[1].set_xlabel("x")
    ax[1].set_ylabel("v(x, 0.5, 0.5)")
    fig.suptitle(f"lid-driven cube, Re 100: {s['cells']} tetrahedra, dt {s['dt']:g}, t = {s['time']:g}")
    fig.tight_layout()
    fig.savefig(os.path.join(ROOT, "docs", "cavity3d.png"), dpi=100)
    return [f"cavity3d: {s['cells']} cells, {s['nodes']} nodes, dt {s['dt']:g}, max CFL {s['cfl_max']:.2f}, "
            f"{s['wall_time']:.0f} s; u min {np.nanmin(u[:, 0]):.4f} at y = {y[np.nanargmin(u[:, 0])]:.2f}, "
            f"v max {np.nanmax(v[:, 1]):.4f}, v min {np.nanmin(v[:, 1]):.4f}"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("what", choices=["dfg", "cavity"])
    ap.add_argument("--meshes", nargs="*", help="dfg3d parameters per mesh, e.g. size=0.05,cylinder_size=0.01")
    ap.add_argument("--ranks", type=int, default=2)
    ap.add_argument("--out")
    ap.add_argument("--set", action="append", default=[])
    a = ap.parse_args()
    a.out = a.out or os.path.join(ROOT, "results", "dfg3d" if a.what == "dfg" else "cavity3d")
    os.makedirs(a.out, exist_ok=True)
    lines = dfg(a) if a.what == "dfg" else cavity(a)
    text = "\n".join(lines)
    open(os.path.join(a.out, "table.md"), "w").write(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
