"""Which solver for the two constant systems, by size: measured, not guessed.

    .venv/bin/python jobs/bench_solvers.py CASE --meshes 'size=0.05' 'size=0.035' ...
                     [--system p_|vel_] [--choices direct cg_boomeramg ...] [--steps 10] [--ranks 2]

Runs CASE for --steps steps once per mesh (the case generator's parameters) and per solver choice
of one system (the other keeps its default), and prints per run: rows, the set-up seconds of the
constant systems (assembly + factorisation or preconditioner set-up, max over ranks), the seconds
per step of that system's stage, its iterations per solve, peak memory per rank, the resident
memory the system's solver set-up added per rank (its factor or preconditioner) and the wall time.
The cheapest choice per size is what fem.DIRECT_MAX_ROWS encodes (README, Performance).  A run
that needs 100 steps pays the set-up once: compare setup + 100 x per-step.  Writes
results/solvers/<case>_<system>.md.
"""
import argparse
import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

CHOICES = {   # name -> PETSc options of the system, without the prefix
    "direct": {"ksp_type": "preonly"},     # fem.direct_solver: redundant Cholesky (<= 100k rows) or MUMPS
    "mumps": {"ksp_type": "preonly", "pc_type": "lu", "pc_factor_mat_solver_type": "mumps"},
    "mumps_cholesky": {"ksp_type": "preonly", "pc_type": "cholesky",
                       "pc_factor_mat_solver_type": "mumps"},
    "redundant_lu": {"ksp_type": "preonly", "pc_type": "redundant", "redundant_pc_type": "lu",
                     "redundant_pc_factor_mat_ordering_type": "nd"},   # the default until 2026-12-18
    "cg_jacobi": {"ksp_type": "cg", "pc_type": "jacobi", "ksp_rtol": 1e-10},
    "cg_bjacobi": {"ksp_type": "cg", "pc_type": "bjacobi", "ksp_rtol": 1e-10},   # ILU(0) per rank
    "cg_jacobi_1e8": {"ksp_type": "cg", "pc_type": "jacobi", "ksp_rtol": 1e-8},
    "cg_sor": {"ksp_type": "cg", "pc_type": "sor", "ksp_rtol": 1e-10},     # local symmetric SOR
    "cg_eisenstat": {"ksp_type": "cg", "pc_type": "eisenstat", "ksp_rtol": 1e-10},  # SSOR, Eisenstat's trick
    "cg_icc": {"ksp_type": "cg", "pc_type": "bjacobi", "sub_pc_type": "icc", "ksp_rtol": 1e-10},
    "cg_boomeramg": {"ksp_type": "cg", "pc_type": "hypre", "pc_hypre_type": "boomeramg",
                     "ksp_rtol": 1e-10},
    "cg_gamg": {"ksp_type": "cg", "pc_type": "gamg", "ksp_rtol": 1e-10},
    # GAMG variants: plain aggregation (no smoothed prolongator: cheaper levels, more
    # iterations); a drop threshold (sparser coarse levels); SOR smoothing on the levels
    "cg_gamg_agg0": {"ksp_type": "cg", "pc_type": "gamg", "pc_gamg_agg_nsmooths": 0, "ksp_rtol": 1e-10},
    "cg_gamg_thr": {"ksp_type": "cg", "pc_type": "gamg", "pc_gamg_threshold": 0.05, "ksp_rtol": 1e-10},
    "cg_gamg_sor": {"ksp_type": "cg", "pc_type": "gamg", "mg_levels_pc_type": "sor", "ksp_rtol": 1e-10},
}
STAGE = {"p_": "V_pressure", "vel_": "IV_viscous"}


def run(case, out, ranks, steps, sets):
    cmd = ["mpirun", "-n", str(ranks), sys.executable, "-m", "pfem2mpi", case, "--out", out, "--overwrite",
           "--quiet", "--steps", str(steps), "--set", "output.every=0",
           "--set", "checkpoint.every=0"]
    for s in sets:
        cmd += ["--set", s]
    r = subprocess.run(cmd, env=dict(os.environ), capture_output=True, text=True)
    if r.returncode != 0:
        return None, r.stderr.strip().splitlines()[-1] if r.stderr.strip() else f"rc {r.returncode}"
    return json.load(open(os.path.join(out, "summary.json"))), None


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("case")
    ap.add_argument("--meshes", nargs="+", required=True, help="generator parameters, e.g. size=0.05,cylinder_size=0.01")
    ap.add_argument("--system", choices=list(STAGE), default="p_")
    ap.add_argument("--choices", nargs="+", default=["direct", "cg_boomeramg", "cg_gamg"],
                    choices=list(CHOICES))
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--ranks", type=int, default=2)
    ap.add_argument("--out", default=os.path.join(ROOT, "results", "solvers"))
    ap.add_argument("--set", action="append", default=[])
    a = ap.parse_args()
    sys.path.insert(0, ROOT)
    from pfem2mpi.config import load_case
    params = load_case(a.case)["mesh"]["params"]
    name = os.path.splitext(os.path.basename(a.case))[0]
    lines = [f"{name}, system {a.system} ({STAGE[a.system]}), {a.ranks} ranks, {a.steps} steps",
             "", "| mesh | cells | nodes | choice | setup s | s per step | iterations | peak MB per rank | solver set-up MB per rank | wall s |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    print("\n".join(lines), flush=True)
    for spec in a.meshes:
        p = dict(params, **{k: float(v) for k, v in (kv.split("=") for kv in spec.split(","))})
        mesh_set = f"mesh.params={{{', '.join(f'{k} = {v!r}' for k, v in p.items())}}}"
        for choice in a.choices:
            opts = {a.system + k: v for k, v in CHOICES[choice].items()}
            opt_set = "solver.petsc_options={" + ", ".join(f"{k} = {v!r}".replace("'", '"')
                                                         for k, v in opts.items()) + "}"
            out = os.path.join(a.out, name, f"{spec}_{a.system}{choice}")
            s, err = run(a.case, out, a.ranks, a.steps, [mesh_set, opt_set] + a.set)
            if s is None:
                line = f"| {spec} | | | {choice} | failed: {err[:120]} | | | | | |"
            else:
                per_step = s["seconds_per_stage"][STAGE[a.system]] / max(s["steps"] - s["first_step"], 1)
                line = (f"| {spec} | {s['cells']} | {s['nodes']} | {choice} | {s['solver_setup_seconds']:.1f} | "
                        f"{per_step:.3f} | {s['solver_iterations'][a.system]:.1f} | "
                        f"{' / '.join(f'{m:.0f}' for m in s['peak_rss_mb'])} | "
                        f"{' / '.join(f'{m:.0f}' for m in s['solver_memory_mb'][a.system])} | "
                        f"{s['wall_time']:.0f} |")
            print(line, flush=True)
            lines.append(line)
    os.makedirs(a.out, exist_ok=True)
    with open(os.path.join(a.out, f"{name}_{a.system}.md"), "w") as f:
        f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
