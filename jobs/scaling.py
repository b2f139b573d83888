"""Strong and weak scaling of pfem2mpi, and its cost against the mesh, stage by stage.

    # strong: the same mesh on 1 and 2 ranks (more ranks: add --oversubscribe, correctness only)
    .venv/bin/python jobs/scaling.py strong cases/dfg_2d2.toml --ranks 1 2 --steps 200

    # weak: the cells grow with the ranks; every size parameter is divided by sqrt(ranks)
    .venv/bin/python jobs/scaling.py weak cases/dfg_2d2.toml --ranks 1 2 --steps 200 \
        --scale mesh.params.size --scale mesh.params.cylinder_size --scale mesh.params.wake_size

    # strong, from a developed flow (a checkpoint of the same case): the partition is balanced
    # on the checkpoint's velocity, as every restart is
    .venv/bin/python jobs/scaling.py strong cases/cylinder_re1000.toml --ranks 1 2 --steps 200 \
        --restart results/cylinder_re1000/checkpoints/ckpt_00004000.h5

    # cost against the mesh on fixed ranks: every size key (and dt, for the same CFL) divided by
    # sqrt(factor), so the nodes grow about as the factor; s per step per node against the first
    .venv/bin/python jobs/scaling.py mesh cases/dfg_2d2.toml --ranks 2 --factors 1 4 16 22 \
        --steps 20 --scale mesh.params.size --scale mesh.params.cylinder_size \
        --scale mesh.params.wake_size --scale time.dt

    # on a cluster, inside one allocation (see jobs/slurm.sh for single runs)
    .venv/bin/python jobs/scaling.py strong CASE --ranks 1 2 4 8 16 --launcher "srun -n {n}"

Each run is `python -m pfem2mpi CASE --steps N` with output and checkpoints off; its
summary.json gives the seconds per step of every stage (maximum over ranks).  Written to --out
(default results/scaling_<mode>_<case>): runs.csv (one row per rank count: cells, particles,
s/step, per-stage s/step, speed-up and efficiency), machine.json (CPU, cores, date, versions) and
scaling.png (speed-up and parallel efficiency per stage against ranks, and the seconds per
step of each stage stacked: where the time goes).

Strong: speed-up S = t_1 / t_n, efficiency S / n.  Weak: efficiency t_1 / t_n (the work per rank
is roughly constant; the table gives the cells per rank so that this can be checked).
"""
import argparse
import csv
import json
import os
import platform
import shlex
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STAGES = ["I_acceleration", "II_streamlines", "II_migration", "III_projection", "IV_viscous",
          "V_pressure", "VI_IX_correction", "reseed", "forces"]


def machine():
    info = {"date": time.strftime("%Y-%m-%d %H:%M"), "host": platform.node(),
            "python": sys.version.split()[0], "cores": os.cpu_count()}
    try:
        with open("/proc/cpuinfo") as f:
            info["cpu"] = next(ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name"))
    except (OSError, StopIteration):
        info["cpu"] = platform.processor()
    try:
        import petsc4py
        info["petsc4py"] = petsc4py.__version__
    except ImportError:
        pass
    return info


def scaled_value(case_path, overrides, key, factor):
    """The value of a (possibly nested) case key (after the overrides) times factor, as a --set
    argument."""
    sys.path.insert(0, ROOT)
    from pfem2mpi.config import load_case
    case = load_case(case_path, overrides)
    node = case
    for k in key.split("."):
        node = node[k]
    return f"{key}={node * factor!r}"


def run_one(args, n, out, factor=None):
    launcher = shlex.split(args.launcher.format(n=n))
    if args.oversubscribe and "mpirun" in launcher[0]:
        launcher.insert(1, "--oversubscribe")
    sets = ["--set", "output.every=0", "--set", "output.plot=false", "--set", "checkpoint.at_end=false",
            "--set", "checkpoint.every=0", "--set", "output.progress_every=100000"]
    for s in args.set:
        sets += ["--set", s]
    if args.mode in ("weak", "mesh"):
        f = n if args.mode == "weak" else factor
        for key in args.scale:
            sets += ["--set", scaled_value(args.case, args.set, key, f ** -0.5)]
    if args.restart:    # --steps bounds the run, not the case's end time (often the checkpoint's)
        sets += ["--restart", os.path.abspath(args.restart), "--set", "time.end=1e9"]
    cmd = launcher + [sys.executable, "-m", "pfem2mpi", args.case, "--out", out, "--overwrite",
                      "--steps", str(args.steps), "--quiet"] + sets + args.petsc
    env = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1")
    print(" ".join(shlex.quote(c) for c in cmd), flush=True)
    r = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"run on {n} ranks failed ({r.returncode}):\n{r.stderr[-3000:]}")
    with open(os.path.join(out, "summary.json")) as f:
        return json.load(f)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mode", choices=["strong", "weak", "mesh"])
    ap.add_argument("case")
    ap.add_argument("--ranks", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--factors", type=float, nargs="+", default=[1, 4, 16],
                    help="mesh mode: the size keys are divided by sqrt(factor), on --ranks[0] ranks")
    ap.add_argument("--repeat", type=int, default=1, help="runs per rank count; the fastest counts")
    ap.add_argument("--scale", action="append", default=[],
                    help="weak / mesh: a size key (or time.dt) divided by sqrt(ranks) / sqrt(factor) (repeatable)")
    ap.add_argument("--set", action="append", default=[], help="passed to every run")
    ap.add_argument("--launcher", default="mpirun -n {n}")
    ap.add_argument("--oversubscribe", action="store_true")
    ap.add_argument("--out", default=None)
    ap.add_argument("--restart", default=None, metavar="CHECKPOINT",
                    help="strong scaling: every run starts from this checkpoint of the case")
    args, args.petsc = ap.parse_known_args()
    if args.restart and args.mode == "weak":
        ap.error("--restart is for strong scaling (weak scaling changes the mesh)")
    if args.mode in ("weak", "mesh") and not args.scale:
        ap.error(f"{args.mode} needs at least one --scale KEY (a mesh size parameter)")
    if args.restart and args.mode == "mesh":
        ap.error("--restart is for strong scaling (the mesh mode changes the mesh)")
    name = os.path.splitext(os.path.basename(args.case))[0]
    out = args.out or os.path.join(ROOT, "results", f"scaling_{args.mode}_{name}")
    os.makedirs(out, exist_ok=True)

    if args.mode == "mesh":
        return mesh_cost(args, out, name)
    rows = []
    for n in args.ranks:
        best = None
        for k in range(args.repeat):
            s = run_one(args, n, os.path.join(out, f"n{n}_{k}"))
            if best is None or s["seconds_per_step"] < best["seconds_per_step"]:
                best = s
        steps = best["steps"] - best.get("first_step", 0)
        if steps <= 0:
            sys.exit(f"the run on {n} ranks took no step (its end time already reached?)")
        row = {"ranks": n, "cells": best["cells"], "nodes": best["nodes"],
               "cells_per_rank": best["cells"] / n, "particles": best["particles"],
               "s_per_step": best["seconds_per_step"],
               "substeps_per_s_per_core": best["substeps_per_second_per_core"]}
        for st in STAGES:
            row[st] = best["seconds_per_stage"][st] / steps
        rows.append(row)
        print(f"  {n} rank(s): {row['s_per_step']:.4f} s/step, {row['cells']} cells", flush=True)

    base = rows[0]
    for row in rows:
        n = row["ranks"] / base["ranks"]
        for key in ["s_per_step"] + STAGES:
            sp = base[key] / row[key] if row[key] > 0 else float("nan")
            row[f"speedup_{key}"] = sp
            row[f"efficiency_{key}"] = sp / n if args.mode == "strong" else sp
    with open(os.path.join(out, "runs.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    with open(os.path.join(out, "machine.json"), "w") as f:
        json.dump(dict(machine(), mode=args.mode, case=args.case, steps=args.steps,
                       launcher=args.launcher, oversubscribe=args.oversubscribe), f, indent=2)
    plot(rows, args.mode, os.path.join(out, "scaling.png"), name)

    print(f"\n{args.mode} scaling, {name}, {args.steps} steps (s/step per stage, max over ranks)")
    print(f"{'stage':18s}" + "".join(f"{r['ranks']:>9d}r" for r in rows) + "   efficiency")
    for key in ["s_per_step"] + STAGES:
        print(f"{key:18s}" + "".join(f"{r[key]:10.4f}" for r in rows) + "   "
              + " ".join(f"{100 * r[f'efficiency_{key}']:5.0f}%" for r in rows[1:]))
    print(f"\n{out}/runs.csv, scaling.png")


def mesh_cost(args, out, name):
    """The mesh mode: seconds per step per node (and per stage) against the mesh, fixed ranks."""
    n = args.ranks[0]
    rows = []
    for f in args.factors:
        s = run_one(args, n, os.path.join(out, f"f{f:g}"), factor=f)
        steps = s["steps"] - s.get("first_step", 0)
        row = {"factor": f, "ranks": n, "cells": s["cells"], "nodes": s["nodes"],
               "particles": s["particles"], "cfl_max": s["cfl_max"],
               "s_per_step": s["seconds_per_step"],
               "us_per_step_per_node": 1e6 * s["seconds_per_step"] / s["nodes"],
               "peak_rss_mb": max(s["peak_rss_mb"]),
               # the peak above the start-up size per owned node, the worst rank (KB)
               "kb_per_node": max(s["memory"]["kb_per_owned_node"]),
               "substeps_per_s_per_core": s["substeps_per_second_per_core"]}
        for st in STAGES:
            row[st] = 1e6 * s["seconds_per_stage"][st] / steps / s["nodes"]
        rows.append(row)
        print(f"  factor {f:g}: {row['nodes']} nodes, {row['s_per_step']:.4f} s/step, "
              f"{row['us_per_step_per_node']:.2f} us/step/node", flush=True)
    with open(os.path.join(out, "runs.csv"), "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    with open(os.path.join(out, "machine.json"), "w") as fh:
        json.dump(dict(machine(), mode="mesh", case=args.case, steps=args.steps, ranks=n,
                       factors=args.factors, scale=args.scale), fh, indent=2)
    b = rows[0]
    print(f"\ncost against the mesh, {name}, {n} rank(s), {args.steps} steps "
          "(microseconds per step per node; stages: max over ranks)")
    print("| nodes | max CFL | s/step | us/step/node | vs first | peak MB/rank | KB/node | "
          + " | ".join(STAGES) + " |")
    print("|" + "---|" * (7 + len(STAGES)))
    for r in rows:
        print(f"| {r['nodes']} | {r['cfl_max']:.2f} | {r['s_per_step']:.4f} | "
              f"{r['us_per_step_per_node']:.2f} | {r['us_per_step_per_node'] / b['us_per_step_per_node']:.2f} | "
              f"{r['peak_rss_mb']:.0f} | {r['kb_per_node']:.1f} | " + " | ".join(f"{r[st]:.2f}" for st in STAGES) + " |")
    print(f"\n{out}/runs.csv")


def plot(rows, mode, path, name):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    n = [r["ranks"] for r in rows]
    color = {k: f"C{i}" for i, k in enumerate(["s_per_step"] + STAGES + ["other"])}
    fig, ax = plt.subplots(1, 3, figsize=(15, 4))
    for key in ["s_per_step"] + STAGES:
        lw = 2.5 if key == "s_per_step" else 1.0
        lab = "whole step" if key == "s_per_step" else key
        ax[0].plot(n, [r[f"speedup_{key}"] for r in rows], "o-", lw=lw, label=lab, color=color[key])
        ax[1].plot(n, [100 * r[f"efficiency_{key}"] for r in rows], "o-", lw=lw, label=lab,
                   color=color[key])
    if mode == "strong":
        ax[0].plot(n, [k / n[0] for k in n], "k--", lw=0.8, label="ideal")
    ax[0].set_ylabel("speed-up" if mode == "strong" else "t_1 / t_n")
    ax[1].set_ylabel("parallel efficiency (%)")
    for a in ax:
        a.set_xlabel("ranks")
        a.grid(alpha=0.3)
    ax[1].axhline(100, color="k", lw=0.8, ls="--")
    ax[0].legend(fontsize=7)
    # where the time goes (the paper's Figure 17): seconds per step of each stage, stacked
    bottom = [0.0] * len(rows)
    for key in STAGES + ["other"]:
        val = [(r["s_per_step"] - sum(r[s] for s in STAGES)) if key == "other" else r[key]
               for r in rows]
        lab = key
        if key == "II_streamlines":      # II_streamlines includes II_migration: show them apart
            val = [v - r["II_migration"] for v, r in zip(val, rows)]
            lab = "II_streamlines (compute)"
        ax[2].bar([str(k) for k in n], val, bottom=bottom, label=lab, color=color[key])
        bottom = [b + v for b, v in zip(bottom, val)]
    ax[2].set_xlabel("ranks")
    ax[2].set_ylabel("s per step")
    ax[2].legend(fontsize=7)
    fig.suptitle(f"{mode} scaling: {name}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
