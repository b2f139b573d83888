"""A whole run: mesh, solver, time loop with forces and progress, run directory, summary."""
import errno
import os
import signal
import time

import numpy as np
from mpi4py import MPI

from . import checkpoint, io, xdmf
from .cli import error_line
from .config import PATH_CFL
from .forces import ForceBoundary, statistics
from .mesh import load_mesh
from .memory import held_mb
from .parallel import GHOST_EXCHANGES, RunError, log, on_root, peak_rss_mb, release_freed_memory, rss_mb
from .probes import PressureProbes
from .solver import Solver


def warmup(comm, dim=2):
    """Compile (or load from numba's cache) every kernel of dimension dim, rank 0 first so that
    ranks never race on writing the cache; keeps compilation out of the timings."""
    from . import _warmup
    if comm.rank == 0:
        _warmup.run(dim)
    comm.Barrier()
    if comm.rank != 0:
        _warmup.run(dim)
    comm.Barrier()


class Stopper:
    """Decides, together on every rank, when to stop early: on SIGTERM / SIGINT / SIGUSR1 (the
    first one; a second one acts as usual) or before `max_wall_time` seconds would run out."""

    SIGNALS = ("SIGTERM", "SIGINT", "SIGUSR1")

    def __init__(self, comm, wall0, max_wall_time=None):
        self.comm, self.wall0, self.max_wall = comm, wall0, max_wall_time
        self.got = 0
        self.old = {}
        for name in self.SIGNALS:
            sig = getattr(signal, name)
            try:
                self.old[sig] = signal.signal(sig, self._handler)
            except ValueError:        # not the main thread
                pass

    def _handler(self, sig, frame):
        if self.got:
            signal.signal(sig, self.old.get(sig, signal.SIG_DFL))
            signal.raise_signal(sig)
        self.got = sig

    def restore(self):
        for sig, h in self.old.items():
            signal.signal(sig, h)

    def check(self, step_seconds, checkpoint_seconds):
        """Collective: None, or the reason to stop after this step."""
        late = 0
        if self.max_wall is not None:
            left = self.max_wall - (time.perf_counter() - self.wall0)
            late = int(left < 2.0 * step_seconds + 2.0 * checkpoint_seconds + 5.0)
        flags = np.array([self.got, late], dtype=np.int64)
        self.comm.Allreduce(MPI.IN_PLACE, flags, op=MPI.MAX)
        sig, late = int(flags[0]), int(flags[1])
        if sig:
            return f"signal {signal.Signals(sig).name}"
        if late:
            return f"--max-wall-time {self.max_wall:g} s"
        return None


def test_hook():
    """PFEM2MPI_TEST_HOOK=name:step[:rank] provokes faults in the tests: kill_in_checkpoint
    (SIGKILL in the middle of the checkpoint written at that step), signal (SIGTERM to itself
    after that step), raise (an exception on that rank after that step), disk_full (a failed
    write, OSError ENOSPC, on that rank after that step), nan (a NaN velocity on that rank
    after that step)."""
    spec = os.environ.get("PFEM2MPI_TEST_HOOK", "")
    if not spec:
        return None
    parts = spec.split(":")
    return parts[0], int(parts[1]), int(parts[2]) if len(parts) > 2 else 0


def run(comm, case, out_dir, max_steps=None, quiet=False, restart=None, max_wall_time=None,
        allow_geo=False, overwrite=False):
    """Run `case` (from the checkpoint `restart`, a path or 'latest', if given); writes the run
    directory and returns the summary dict (every rank).  allow_geo: mesh.read_gmsh; overwrite:
    io.claim (a new run in a directory that holds one is refused without it)."""
    wall0 = time.perf_counter()
    say = (lambda *a: None) if quiet else (lambda *a: log(comm, *a))
    if restart is not None:      # check the checkpoint before anything is written
        ck_path, ck_attrs = checkpoint.open_checkpoint(comm, restart, out_dir, case)
    continuing = comm.bcast(restart is not None and on_root(comm, checkpoint.belongs_to, ck_path,
                                                            out_dir))
    remove = on_root(comm, io.claim, out_dir, overwrite, case.get("source"),
                     int(ck_attrs["step"]) if continuing else None)
    if comm.rank == 0:
        import gmsh  # noqa: F401  (rank 0 reads the mesh: the library, ~50 MB resident, is start-up)
    rss0 = rss_mb()
    # a restart balances the partition on the checkpoint's flow (streamline sub-steps per cell)
    # unless checkpoint.rebalance is false (then the fresh start's partition: bitwise continuation)
    rebalance = restart is not None and case["checkpoint"]["rebalance"]
    mesh = load_mesh(comm, case, velocity_from=ck_path if rebalance else None, allow_geo=allow_geo)
    # the kernels after the mesh and its boundary names are checked (no numba before this), so
    # that a bad mesh fails in seconds; their code is start-up, not the mesh's
    r = rss_mb()
    for dim in range(2, mesh.dim + 1):
        warmup(comm, dim)
    rss0 += rss_mb() - r
    solver = Solver(mesh, case)
    solver.counters.start_rss_mb = rss0
    try:
        summary = march(comm, case, out_dir, mesh, solver, wall0, say, max_steps, restart,
                        ck_path if restart is not None else None,
                        ck_attrs if restart is not None else None, max_wall_time, remove,
                        continuing)
    except RunError:            # raised on every rank together: the clean-up is collective too
        solver.ops.destroy()
        raise
    # (any other exception is one rank's: it aborts the job, with no collective clean-up)
    solver.ops.destroy()
    return summary


def starting_state(comm, solver, mesh, restart, ck_path, ck_attrs, say):
    """The initial state, or the one restored from the checkpoint ck_path with the logs it
    holds (dict on every rank; empty for a fresh start)."""
    hist = None
    if restart is not None:
        on_root(comm, checkpoint.check_mesh, ck_path, ck_attrs, mesh)
        s, hist = checkpoint.read(comm, ck_path, mesh, solver, ck_attrs)
        if float(ck_attrs["dt"]) != solver.dt:
            # V^{n-1}, a^{n-1} belong to the old step: the first new step goes without them
            s.V_prev = s.A_prev = s.Pi_prev = None
            say(f"pfem2mpi: time.dt changes from {float(ck_attrs['dt']):g} to {solver.dt:g} at "
                f"the restart")
        checkpoint.restore_counters(comm, ck_path, solver)
        say(f"pfem2mpi: restart from {ck_path} (step {s.step}, t = {s.t:.6g}, written on "
            f"{ck_attrs['ranks']} rank(s))")
    else:
        s = solver.initial_state()
    # room for the particles to grow now, while memory is low: the first step's arrivals would
    # otherwise regrow every buffer inside the streamline stage, at the step's peak (DFG 3D-1Z,
    # 1M particles a rank: 53-84 MB there)
    s.parts.reserve(len(s.parts) + 1)
    release_freed_memory()      # the seeding's (or the checkpoint read's) temporaries
    return s, comm.bcast(hist, root=0) or {}


class Records:
    """What a run records every step: the forces on the case's boundaries, the pressure at its
    points, the CFL numbers; the CSV logs (rank 0) and the histories of the summary continue
    those of a restart (hist)."""

    def __init__(self, comm, case, mesh, hist):
        """Checks the force boundaries and pressure points against the mesh; writes nothing
        (open_logs does, once the run directory is prepared)."""
        self.comm, self.case = comm, case
        fc = case["forces"]
        d = mesh.dim
        self.rho, self.mu = case["fluid"]["density"], case["fluid"]["viscosity"]
        # force coefficients: 2 F / (rho U^2 L) in 2D (per unit depth), 2 F / (rho U^2 A) in 3D
        self.qref = 0.5 * self.rho * fc["reference_velocity"] ** 2 * (
            fc["reference_length"] if d == 2 else fc["reference_area"])
        self.bodies = {b: ForceBoundary(mesh, mesh.boundary_nodes(b)) for b in fc["boundaries"]}
        self.probes = (PressureProbes(mesh, fc["pressure_points"], case.get("source", "the case"))
                       if fc["pressure_points"] else None)
        probes = self.probes
        self.hist, self.dim, self.logs = hist, d, {}
        self.dp_hist = ([(r[1], r[4]) for r in hist.get("pressure", [])]
                        if probes and len(probes.points) == 2 else [])
        icd = io.FORCE_HEADER[d].index("cd")
        self.history = {b: [(r[1], r[icd], r[icd + 1]) for r in hist.get(f"forces_{b}", [])]
                        for b in self.bodies}
        cfl_rows = hist.get("steps", np.zeros((0, 5)))
        self.cfl_max = float(np.max(cfl_rows[:, 2])) if len(cfl_rows) else 0.0
        self.cfl_hist = list(cfl_rows[:, 3])

    def open_logs(self, out_dir):
        """The CSV logs (rank 0), continuing the rows of a restart."""
        hist, d, probes = self.hist, self.dim, self.probes
        self.logs = on_root(self.comm, lambda: dict(
            {f"forces_{b}": io.ForceLog(out_dir, b, hist.get(f"forces_{b}"), d) for b in self.bodies},
            steps=io.StepLog(out_dir, hist.get("steps")),
            **({"pressure": io.PressureLog(out_dir, len(probes.points), hist.get("pressure"))}
               if probes else {}))) or {}

    def add(self, s, V0, dt, cmax, cmean, alive):
        """Record step s.step (V0: the velocity before it, for the forces' rho dV/dt)."""
        root = self.comm.rank == 0
        for b, body in self.bodies.items():
            f = body.force(s.V.a, V0, s.p.a[:, 0], self.rho, self.mu, dt)
            self.history[b].append((s.t, f[0] / self.qref, f[1] / self.qref))
            if root:
                self.logs[f"forces_{b}"].add(s.step, s.t, *f, *(f / self.qref))
        if self.probes:
            pv = self.probes.values(s.p.a[:, 0])
            dp = [pv[0] - pv[1]] if len(pv) == 2 else []
            self.dp_hist += [(s.t, dp[0])] if dp else []
            if root:
                self.logs["pressure"].add(s.step, s.t, *pv, *dp)
        if (cmax > PATH_CFL >= self.cfl_max and self.case["solver"]["pressure_gradient"] == "path"
                and root):          # a warning: printed even with --quiet
            error_line(f"pfem2mpi: warning: max CFL {cmax:.3g} at step {s.step}: solver."
                       f"pressure_gradient = 'path' grows grid-scale waves above a max CFL of "
                       f"about {PATH_CFL:g}; consider 'trapezoidal' (see solver.py)")
        self.cfl_max = max(self.cfl_max, cmax)
        self.cfl_hist.append(cmean)
        if root:
            self.logs["steps"].add(s.step, s.t, cmax, cmean, alive)

    def progress(self, s, cmax, cmean, alive, seconds_per_step):
        forces = "  ".join(f"{b}: cd {h[-1][1]:+.4f} cl {h[-1][2]:+.4f}"
                           for b, h in self.history.items())
        return (f"step {s.step:6d}  t {s.t:9.4f}  CFL max {cmax:5.2f} mean {cmean:5.3f}  "
                f"particles {alive}  {seconds_per_step:6.3f} s/step  {forces}")

    def close(self):
        for lg in self.logs.values():
            lg.close()


def blown_up(s, problem, good, save, out_dir, at=None):
    """The RunError of a failed step; saves the last good state first (good: its snapshot, or
    None when the run keeps no checkpoints).  at: (step, t) of a step that raised before its
    end (a boundary value not finite, a solver that diverged: collective RunErrors); None: the
    step s ended and failed the health check."""
    bad_step, bad_t = at if at is not None else (s.step, s.t)
    note = ""
    if good is not None:
        s.restore(good)
        save()
        note = (f"; the last good step {s.step} (t = {s.t:.6g}) is saved in "
                f"{checkpoint.directory(out_dir)}")
    hint = (" (the run blew up: try a smaller time.dt)"
            if at is None and ("finite" in problem or "CFL" in problem) else "")
    return RunError(f"stopped at step {bad_step}, t = {bad_t:.6g}: {problem}{hint}{note}")


def last_step(case, s, dt, max_steps):
    """The step the run ends after: the case's end time, time.max_steps, --max-steps."""
    nsteps = s.step + max(int(round((case["time"]["end"] - s.t) / dt)), 0)
    if case["time"]["max_steps"]:
        nsteps = min(nsteps, case["time"]["max_steps"])
    if max_steps is not None:
        nsteps = min(nsteps, s.step + max_steps)
    return nsteps


def march(comm, case, out_dir, mesh, solver, wall0, say, max_steps, restart, ck_path, ck_attrs,
          max_wall_time, remove=None, continuing=False):
    """The initial (or restored) state, the run directory's logs (remove: rank 0's list of an
    earlier run's files that io.prepare removes first, io.claim; continuing: the restart's
    checkpoint is one of out_dir's), the time loop and the summary."""
    s, hist = starting_state(comm, solver, mesh, restart, ck_path, ck_attrs, say)
    rec = Records(comm, case, mesh, hist)       # (its checks, before anything is written)
    on_root(comm, io.prepare, out_dir, case, remove or ())
    rec.open_logs(out_dir)
    say(f"pfem2mpi: {case['name']}: {mesh.n_cells} cells, {mesh.n_nodes} nodes, "
        f"{comm.allreduce(len(s.parts))} particles, {comm.size} rank(s), dt = {solver.dt}")
    dt = solver.dt
    nsteps = last_step(case, s, dt, max_steps)
    ck = case["checkpoint"]
    out_every = case["output"]["every"]
    # fields.h5/.xdmf: every output.every steps, and the final fields in any case
    series = xdmf.FieldSeries(comm, out_dir, mesh, case["output"]["particles"],
                              restart_step=s.step if restart is not None else None)
    if out_every and restart is None:
        series.write(s)
    hook = test_hook()
    stopper = Stopper(comm, wall0, max_wall_time)
    # a restart does not write again the checkpoint it started from (but one into another
    # run directory gets its own copy at the end)
    stopped, ck_last, ck_seconds = None, (s.step if continuing else -1), 0.0
    first_step = s.step
    substeps0 = solver.counters.substeps     # a restart restores the run's total on rank 0
    # a copy of the state before each step, to checkpoint the last good one after a blow-up
    keep_good = bool(ck["every"] or ck["at_end"]) and ck["last_good"]
    good = None
    GHOST_EXCHANGES.update({k: 0 for k in GHOST_EXCHANGES})   # the loop's own (summary "halo")
    loop0 = time.perf_counter()

    def save():
        nonlocal ck_last, ck_seconds
        kill = None
        if hook and hook[0] == "kill_in_checkpoint" and hook[1] == s.step and comm.rank == hook[2]:
            kill = lambda stage: os.kill(os.getpid(), signal.SIGKILL)   # noqa: E731
        with solver.timer("checkpoint"):
            path, ck_seconds = checkpoint.write(comm, out_dir, mesh, solver, s, case, rec.logs,
                                                ck["keep"], hook=kill)
        ck_last = s.step
        say(f"checkpoint {path} ({ck_seconds:.2f} s)")

    def provoked(name):          # a fault the tests ask for after this step, on one rank
        return hook and hook[0] == name and hook[1] == s.step and comm.rank == hook[2]

    try:
        while s.step < nsteps:
            t_step = time.perf_counter()
            good = s.snapshot(good) if keep_good else None
            try:
                V0 = solver.step(s)
            except RunError as e:       # raised on every rank together (parallel.RunError)
                raise blown_up(s, str(e), good, save, out_dir, (s.step + 1, s.t + dt)) from None
            if provoked("nan"):
                s.V.a[0] = np.nan
            problem, cmax, cmean, alive = solver.health(s, case["time"]["max_cfl"])
            if problem is not None:
                raise blown_up(s, problem, good, save, out_dir)
            with solver.timer("forces"):
                rec.add(s, V0, dt, cmax, cmean, alive)
            if s.step % case["output"]["progress_every"] == 0 or s.step == nsteps:
                say(rec.progress(s, cmax, cmean, alive,
                                 (time.perf_counter() - loop0) / (s.step - first_step)))
            if out_every and s.step % out_every == 0:
                with solver.timer("output"):
                    series.write(s)
            if provoked("signal"):
                os.kill(os.getpid(), signal.SIGTERM)
            if provoked("raise"):
                raise RuntimeError(f"test hook: rank {comm.rank} raises after step {s.step}")
            if provoked("disk_full"):         # as a write of this rank's would fail
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC),
                              os.path.join(out_dir, "steps.csv"))
            stopped = stopper.check(time.perf_counter() - t_step, ck_seconds)
            if (ck["every"] and s.step % ck["every"] == 0) or stopped:
                save()
            if stopped:
                say(f"pfem2mpi: stopped by {stopped} after step {s.step} (t = {s.t:.6g}); "
                    f"continue with --restart latest")
                break
        if ck["at_end"] and ck_last != s.step:
            save()
        if not out_every or s.step % out_every != 0:
            with solver.timer("output"):
                series.write(s)
    finally:
        stopper.restore()
        rec.close()

    loop_time = time.perf_counter() - loop0
    summary = summarise(comm, case, mesh, solver, s, rec.history, rec.dp_hist,
                        (rec.cfl_max, rec.cfl_hist), (wall0, loop_time), first_step, substeps0,
                        ck_path if restart is not None else None, stopped)
    summary["memory"] = memory_summary(comm, mesh, solver, s, good)
    if comm.rank == 0:
        io.write_summary(out_dir, summary)
        if case["output"]["plot"] and rec.bodies:
            io.plot_forces(out_dir, {b: rec.logs[f"forces_{b}"] for b in rec.bodies})
    say(report(summary))
    return summary


def halo(comm, mesh, migrator, steps):
    """Per rank: owned and ghost cells and nodes, neighbour ranks, and per step of this run the
    particles and bytes sent, the migration rounds and the ghost exchanges (values per node,
    forward and reverse): the numbers of the README's communication model (collective)."""
    n = max(steps, 1)
    mine = {"cells_owned": mesh.n_own_cells, "cells_ghost": len(mesh.cells) - mesh.n_own_cells,
            "nodes_owned": mesh.n_own_nodes, "nodes_ghost": len(mesh.points) - mesh.n_own_nodes,
            "neighbours": len(mesh.neighbours), "particles_sent_per_step": migrator.sent_total / n,
            "bytes_sent_per_step": migrator.bytes_total / n}
    per_rank = comm.allgather(mine)
    out = {k: [r[k] for r in per_rank] for k in mine}
    out["rounds_per_step"] = migrator.rounds_total / n
    out["ghost_exchanges_per_step"] = {k: v / n for k, v in GHOST_EXCHANGES.items()}
    return out


def summarise(comm, case, mesh, solver, s, history, dp_hist, cfl, times, first_step, substeps0,
              restarted_from, stopped):
    """The run's summary (summary.json), the same on every rank (collective): sizes, steps,
    CFL, timings per stage, particle balance and counters, per-rank load, force statistics."""
    fc = case["forces"]
    dt = solver.dt
    cfl_max, cfl_hist = cfl
    wall0, loop_time = times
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
        "seconds_per_step": loop_time / max(s.step - first_step, 1),
        "first_step": first_step, "restarted_from": restarted_from,
        "stopped": stopped,
        "seconds_per_stage": secs,
        "particle_balance": {"seeded": s.seeded, "outflow": s.outflow, "deleted": s.deleted,
                             "alive": alive},
        "substeps": comm.allreduce(c.substeps, op=MPI.SUM),
        "halo_overruns": comm.allreduce(c.overruns, op=MPI.SUM),
        "empty_node_projections": comm.allreduce(c.empty_nodes, op=MPI.SUM),
        "empty_node_backtracks_failed": comm.allreduce(c.backtrack_failed, op=MPI.SUM),
        "empty_node_paths_handed_on": comm.allreduce(c.backtrack_sent, op=MPI.SUM),
        "migration": {"sent": comm.allreduce(solver.migrator.sent_total, op=MPI.SUM),
                      "rounds": solver.migrator.rounds_total,
                      # per rank: seconds in the exchanges, and the part of them spent waiting
                      # for a slower rank's streamlines (load imbalance, round by round)
                      "seconds": comm.allgather(solver.migrator.seconds),
                      "wait_seconds": comm.allgather(solver.migrator.wait_seconds)},
        "halo": halo(comm, mesh, solver.migrator, s.step - first_step),
        "load_balance": {   # per rank: owned cells, particles, sub-steps, streamline compute time
            "partition": mesh.partition_basis,      # "estimate" / "checkpoint" (mesh.load_mesh)
            "cells": comm.allgather(mesh.n_own_cells),
            "particles": comm.allgather(len(s.parts)),
            "substeps": comm.allgather(c.substeps - substeps0),   # this run's, not the restored
            "streamline_seconds": comm.allgather(c.seconds["II_streamlines"]
                                                 - c.seconds["II_migration"]),
            "seconds_per_stage": comm.allgather(dict(c.seconds))},
        "forces": stats,
        "reference": case.get("reference", {}),
        "peak_rss_mb": comm.allgather(peak_rss_mb()),
        # the constant systems: set-up seconds (max over ranks) and this run's iterations per
        # solve (1 for a factorisation)
        "solvers": solver.ops.kinds(),      # solver.factorise, fem.DIRECT_MAX_ROWS, petsc_options
        "solver_setup_seconds": comm.allreduce(c.setup_seconds, op=MPI.MAX),
        "solver_iterations": {k: v / max(c.solves, 1) for k, v in c.iterations.items()},
        # resident memory each system's solver added at set-up (LU factor or preconditioner), MB per rank
        "solver_memory_mb": {k: comm.allgather(v) for k, v in solver.ops.solver_mb.items()},
    }
    if dp_hist:
        t, dp = np.array(dp_hist).T
        sel = t >= fc["average_from"]
        summary["delta_p"] = {"mean": float(dp[sel].mean()) if sel.any() else None,
                              "last": float(dp[-1]), "window": [fc["average_from"], float(t[-1])]}
    taken = comm.allreduce(c.substeps - substeps0, op=MPI.SUM)
    summary["substeps_per_second_per_core"] = (   # this run's sub-steps over this run's seconds
        taken / max(comm.size * max(secs["II_streamlines"] - secs["II_migration"], 1e-9), 1e-9))
    # the same over the kernel's own time (without stage II's bookkeeping: sub-step counts,
    # cell forms, compaction, sorting), summed over the ranks
    summary["substeps_per_second_per_core_kernel"] = (
        taken / max(comm.allreduce(c.kernel_seconds, op=MPI.SUM), 1e-9))
    return summary


def memory_summary(comm, mesh, solver, s, good):
    """Per rank: the resident MB at start-up (before the mesh), the peak above it per owned
    node (KB: issue 14's measure), and the MB held by each part's arrays and matrices
    (memory.held_mb; good: the copy of the state kept before each step; the constant systems'
    factors are solver_memory_mb)."""
    start, peak = solver.counters.start_rss_mb, peak_rss_mb()
    held = held_mb([("mesh", mesh), ("particles", s.parts), ("matrices", solver.ops),
                    ("fields", s), ("solver", solver), ("last_good_copy", good)])
    return {"start_rss_mb": comm.allgather(start),
            "kb_per_owned_node": comm.allgather((peak - start) * 1024 / max(mesh.n_own_nodes, 1)),
            "held_mb": {k: comm.allgather(v) for k, v in held.items()}}


def report(summary):
    """Text table: force statistics beside the case's reference values."""
    lines = [f"{summary['steps'] - summary.get('first_step', 0)} steps in {summary['loop_time']:.1f} s "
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
    if summary.get("delta_p"):
        v, r = summary["delta_p"]["mean"], ref.get("delta_p")
        rs = ""
        if isinstance(r, list) and v is not None:
            rs = f"   reference [{r[0]}, {r[1]}]" + ("  ok" if r[0] <= v <= r[1] else "  outside")
        elif isinstance(r, (int, float)) and v is not None:
            rs = f"   reference {r}  ({100 * (v - r) / r:+.2f}%)"
        lines.append(f"pressure difference over t >= {summary['delta_p']['window'][0]}:")
        lines.append(f"  {'delta_p':13s} {'-' if v is None else f'{v:.5f}':>9s}{rs}")
    return "\n".join(lines)
