"""A whole run: mesh, solver, time loop with forces and progress, run directory, summary."""
import time

import numpy as np
from mpi4py import MPI

from . import io
from .forces import ForceBoundary, statistics
from .mesh import load_mesh
from .parallel import RunError, log, on_root
from .solver import Solver


def warmup(comm):
    """Compile (or load from numba's cache) every kernel, rank 0 first so that ranks never race
    on writing the cache; keeps compilation out of the timings."""
    from . import _warmup
    if comm.rank == 0:
        _warmup.run()
    comm.Barrier()
    if comm.rank != 0:
        _warmup.run()
    comm.Barrier()


def run(comm, case, out_dir, max_steps=None, quiet=False):
    """Run `case`; writes the run directory on rank 0 and returns the summary dict (every rank)."""
    wall0 = time.perf_counter()
    on_root(comm, io.prepare, out_dir, case)
    warmup(comm)
    mesh = load_mesh(comm, case)
    solver = Solver(mesh, case)
    s = solver.initial_state()
    say = (lambda *a: None) if quiet else (lambda *a: log(comm, *a))
    say(f"pfem2mpi: {case['name']}: {mesh.n_cells} cells, {mesh.n_nodes} nodes, "
        f"{s.seeded} particles, {comm.size} rank(s), dt = {solver.dt}")

    fc = case["forces"]
    rho, mu = case["fluid"]["density"], case["fluid"]["viscosity"]
    qref = 0.5 * rho * fc["reference_velocity"] ** 2 * fc["reference_length"]
    bodies = {b: ForceBoundary(mesh, mesh.boundary_nodes(b)) for b in fc["boundaries"]}
    logs = on_root(comm, lambda: {b: io.ForceLog(out_dir, b) for b in bodies}) or {}
    steps = on_root(comm, io.StepLog, out_dir)

    dt, end = solver.dt, case["time"]["end"]
    nsteps = int(round(end / dt))
    if case["time"]["max_steps"]:
        nsteps = min(nsteps, case["time"]["max_steps"])
    if max_steps is not None:
        nsteps = min(nsteps, max_steps)
    cfl_max, cfl_hist = 0.0, []
    loop0 = time.perf_counter()
    history = {b: [] for b in bodies}
    try:
        for _ in range(nsteps):
            V0 = solver.step(s)
            with solver.timer("forces"):
                for b, body in bodies.items():
                    fx, fy = body.force(s.V.a, V0, s.p.a[:, 0], rho, mu, dt)
                    history[b].append((s.t, fx / qref, fy / qref))
                    if comm.rank == 0:
                        logs[b].add(s.step, s.t, fx, fy, fx / qref, fy / qref)
            cmax, cmean = solver.cfl(s.V)
            cfl_max = max(cfl_max, cmax)
            cfl_hist.append(cmean)
            solver.check_finite(s)
            alive, expected = solver.balance(s)
            if comm.rank == 0:
                steps.add(s.step, s.t, cmax, cmean, alive)
            if alive != expected:
                raise RunError(f"particle balance broken at step {s.step}: {alive} alive, but "
                               f"seeded {s.seeded} - outflow {s.outflow} - deleted {s.deleted} = "
                               f"{expected}")
            if s.step % case["output"]["progress_every"] == 0 or s.step == nsteps:
                el = time.perf_counter() - loop0
                forces = "  ".join(f"{b}: cd {h[-1][1]:+.4f} cl {h[-1][2]:+.4f}"
                                   for b, h in history.items())
                say(f"step {s.step:6d}  t {s.t:9.4f}  CFL max {cmax:5.2f} mean {cmean:5.3f}  "
                    f"particles {alive}  {el / s.step:6.3f} s/step  {forces}")
    finally:
        if comm.rank == 0:
            for lg in list(logs.values()) + [steps]:
                lg.close()

    loop_time = time.perf_counter() - loop0
    stats = {b: statistics([h[0] for h in hist], [h[1] for h in hist], [h[2] for h in hist],
                           fc["average_from"], fc["reference_velocity"], fc["reference_length"],
                           fc["smooth_time"] or None)
             for b, hist in history.items()}
    c = solver.counters
    secs = {k: comm.allreduce(v, op=MPI.MAX) for k, v in c.seconds.items()}
    alive, _ = solver.balance(s)
    summary = {
        "case": case["name"], "ranks": comm.size, "cells": mesh.n_cells, "nodes": mesh.n_nodes,
        "particles": alive, "steps": s.step, "time": s.t, "dt": dt,
        "cfl_max": cfl_max, "cfl_mean": float(np.mean(cfl_hist)) if cfl_hist else 0.0,
        "wall_time": time.perf_counter() - wall0, "loop_time": loop_time,
        "seconds_per_step": loop_time / max(s.step, 1),
        "seconds_per_stage": secs,
        "particle_balance": {"seeded": s.seeded, "outflow": s.outflow, "deleted": s.deleted,
                             "alive": alive},
        "substeps": comm.allreduce(c.substeps, op=MPI.SUM),
        "halo_overruns": comm.allreduce(c.overruns, op=MPI.SUM),
        "empty_node_projections": comm.allreduce(c.empty_nodes, op=MPI.SUM),
        "empty_node_backtracks_failed": comm.allreduce(c.backtrack_failed, op=MPI.SUM),
        "migration": {"sent": comm.allreduce(solver.migrator.sent_total, op=MPI.SUM),
                      "rounds": solver.migrator.rounds_total},
        "forces": stats,
        "reference": case.get("reference", {}),
    }
    summary["substeps_per_second_per_core"] = (
        summary["substeps"] / max(comm.size * max(secs["II_streamlines"] - secs["II_migration"], 1e-9), 1e-9))
    gather_fields(comm, mesh, s, out_dir)
    if comm.rank == 0:
        io.write_summary(out_dir, summary)
        if case["output"]["plot"] and bodies:
            io.plot_forces(out_dir, logs)
    say(report(summary))
    return summary


def gather_fields(comm, mesh, s, out_dir):
    """Collect the owned nodal fields on rank 0 in mesh numbering and write fields.npz."""
    n, nc = mesh.n_own_nodes, mesh.n_own_cells
    nodes = comm.gather((mesh.node_mid[:n], mesh.points[:n], s.V.own.copy(), s.p.own[:, 0].copy()),
                        root=0)
    cells = comm.gather((mesh.cell_gid[:nc], mesh.node_mid[mesh.cells[:nc]]), root=0)
    if comm.rank == 0:
        N = mesh.n_nodes
        pts, V, p = np.zeros((N, 2)), np.zeros((N, 2)), np.zeros(N)
        for mid, x, v, pp in nodes:
            pts[mid], V[mid], p[mid] = x, v, pp
        conn = np.zeros((mesh.n_cells, 3), dtype=np.int64)
        for gid, c in cells:
            conn[gid] = c
        io.write_fields(out_dir, pts, conn, V, p, s.t, s.step)


def report(summary):
    """Text table: force statistics beside the case's reference values."""
    lines = [f"{summary['steps']} steps in {summary['loop_time']:.1f} s "
             f"({summary['seconds_per_step']:.3f} s/step), max CFL {summary['cfl_max']:.2f}, "
             f"mean CFL {summary['cfl_mean']:.3f}"]
    ref = summary.get("reference", {})
    for b, st in summary["forces"].items():
        lines.append(f"forces on {b!r} over t >= {st['window'][0]}:")
        for k in ("cd_mean", "cd_max", "cd_amplitude", "cl_mean", "cl_max", "cl_amplitude",
                  "strouhal"):
            if k not in st:
                continue
            v = st[k]
            r = ref.get(k)
            rs = ""
            if isinstance(r, list):
                rs = f"   reference [{r[0]}, {r[1]}]" + ("  ok" if v is not None and r[0] <= v <= r[1]
                                                       else "  outside")
            elif isinstance(r, (int, float)) and v is not None:
                rs = f"   reference {r}  ({100 * (v - r) / r:+.2f}%)"
            lines.append(f"  {k:13s} {'-' if v is None else f'{v:.4f}':>9s}{rs}")
    return "\n".join(lines)
