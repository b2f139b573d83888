"""Soak test of the start-up: many short back-to-back runs, counting the failures by kind.

    PYTHONPATH=. .venv/bin/python jobs/soak.py --runs 300 --ranks 1 2 --kill-every 10 \
        --keep results/soak [--direct-stderr] [--phase-log]

Run i (0-based) uses ranks[i % len(ranks)] MPI ranks on a tiny mesh of a case (default the
Re 100 cavity with mesh size 0.1, 3 steps), each into a fresh --out directory.  Every
--kill-every-th run is instead a long one whose processes (mpirun and its ranks) are all
SIGKILLed after a random delay, so that the next run follows a killed one (left-over Open MPI
session directories, numba cache files, ...); killed runs are not counted.

A run fails if its exit status is not 0 (or it times out).  Each failure is classified: exit
status, whether a Python traceback appeared (in mpirun's output or in a rank's own stderr
file), whether mpirun reported an MPI_ABORT, whether the run directory was left empty, and
whether it is the "silent exit" (tests/conftest.py: status 1, "exited with non-zero status", no
traceback, nothing from pfem2mpi).  The mpirun stdout/stderr, the per-rank stderr and phase
files and the command of every failed run are kept in --keep/run-NNNN/.

--direct-stderr runs each rank as `sh -c 'exec python ... 2>DIR/rank$OMPI_COMM_WORLD_RANK.err'`:
its stderr goes straight to a file, not through mpirun's I/O forwarding.  PYTHONFAULTHANDLER=1
is always exported.  --phase-log runs the ranks through jobs/_soak_rank.py, which appends a
line per start-up stage to DIR/rank<r>.phase.  --exit-trace preloads jobs/soak_exit_trace.c: a
non-zero exit() logs its C backtrace (and the Python stacks) to DIR/rank<r>.exit (.pystack).

Last line: `soak: F failures of N runs (kind: count, ...; K killed runs, T s)`.
"""
import argparse
import collections
import os
import random
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def parse():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=100, help="number of counted (not killed) runs")
    p.add_argument("--ranks", type=int, nargs="+", default=[1, 2],
                   help="rank counts, used in turn (default 1 2)")
    p.add_argument("--kill-every", type=int, default=0,
                   help="every k-th run is SIGKILLed mid-run (0: never)")
    p.add_argument("--kill-after", type=float, nargs=2, default=[0.3, 3.0], metavar=("MIN", "MAX"),
                   help="the SIGKILL comes after a delay uniform in [MIN, MAX] s")
    p.add_argument("--keep", default=os.path.join(ROOT, "results", "soak"),
                   help="where the output of failed runs is kept")
    p.add_argument("--direct-stderr", action="store_true",
                   help="each rank's stderr goes straight to a file, not through mpirun")
    p.add_argument("--phase-log", action="store_true",
                   help="ranks log their start-up phases (jobs/_soak_rank.py)")
    p.add_argument("--exit-trace", action="store_true",
                   help="preload jobs/soak_exit_trace.c (built with gcc): a non-zero exit() or "
                        "_exit() in a rank logs its C backtrace to DIR/rank<r>.exit (and, with "
                        "--phase-log, the Python stacks to DIR/rank<r>.pystack)")
    p.add_argument("--case", default=os.path.join(ROOT, "cases", "cavity_re100.toml"))
    p.add_argument("--set", action="append", default=None, metavar="SECTION.KEY=VALUE",
                   help="case overrides (default: mesh.params.size=0.1, wall_size=0.1)")
    p.add_argument("--steps", type=int, default=3)
    p.add_argument("--stdin", choices=["inherit", "devnull"], default="inherit",
                   help="mpirun's stdin (it forwards it to rank 0)")
    p.add_argument("--timeout", type=float, default=300.0)
    p.add_argument("--python", default=sys.executable)
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--stop-after", type=int, default=0,
                   help="stop after this many failures (0: never)")
    p.add_argument("-v", "--verbose", action="store_true", help="one line per run")
    return p.parse_args()


def command(args, nranks, out, logs, steps, preload=None):
    overrides = args.set if args.set is not None else ["mesh.params.size=0.1",
                                                       "mesh.params.wall_size=0.1"]
    prog = ([os.path.join(ROOT, "jobs", "_soak_rank.py")] if args.phase_log
            else ["-m", "pfem2mpi"])
    py = [args.python] + prog + [args.case, "--out", out, "--steps", str(steps)]
    for s in overrides + (["time.end=1e9"] if steps > args.steps else []):
        py += ["--set", s]
    if args.direct_stderr:
        py = ["sh", "-c", 'exec "$@" 2>"$SOAK_LOGS/rank$OMPI_COMM_WORLD_RANK.err"', "sh"] + py
    pre = ["-x", f"LD_PRELOAD={preload}"] if preload else []
    return ["mpirun", "-n", str(nranks), "--oversubscribe", "-x", "SOAK_LOGS", "-x",
            "SOAK_PHASE_DIR", "-x", "PYTHONFAULTHANDLER", "-x", "PYTHONPATH"] + pre + py


def descendants(pid):
    """pid and every process below it (Open MPI puts each rank in a process group of its own,
    so a killpg of mpirun's group would leave the ranks running)."""
    children = collections.defaultdict(list)
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children[ppid].append(int(d))
    out, todo = [], [pid]
    while todo:
        q = todo.pop()
        out.append(q)
        todo += children.get(q, [])
    return out


def classify(rc, timed_out, out, err, logs, out_dir):
    texts = [out, err] + [open(os.path.join(logs, f), errors="replace").read()
                          for f in sorted(os.listdir(logs)) if f.endswith(".err")]
    tb = any("Traceback" in t for t in texts)
    fatal = any("Fatal Python error" in t for t in texts)
    empty = not os.path.isdir(out_dir) or not os.listdir(out_dir)
    silent = (rc == 1 and "exited with non-zero status" in err and "Exit code:    1" in err
              and "Traceback" not in err and "pfem2mpi" not in err and "pfem2mpi" not in out)
    kind = ["timeout" if timed_out else f"rc={rc}"]
    if silent:
        kind.append("silent")
    if "MPI_ABORT" in err:
        kind.append("abort")
    if tb:
        kind.append("traceback")
    if fatal:
        kind.append("fatal")
    if empty:
        kind.append("dir-empty")
    return " ".join(kind)


def main():
    args = parse()
    rng = random.Random(args.seed)
    base = tempfile.mkdtemp(prefix="soak-")
    env = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
               PYTHONFAULTHANDLER="1")
    env["PYTHONPATH"] = ROOT + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    os.makedirs(args.keep, exist_ok=True)
    preload = None
    if args.exit_trace:
        preload = os.path.join(base, "soak_exit_trace.so")
        subprocess.run(["gcc", "-shared", "-fPIC", "-O1", "-o", preload,
                        os.path.join(ROOT, "jobs", "soak_exit_trace.c"), "-ldl"], check=True)
    kinds = collections.Counter()
    failures = killed = counted = i = 0
    t0 = time.perf_counter()
    prev_killed = False
    while counted < args.runs:
        nranks = args.ranks[i % len(args.ranks)]
        kill = args.kill_every > 0 and i % args.kill_every == args.kill_every - 1
        run_dir = os.path.join(base, f"run-{i:04d}")
        out_dir, logs = os.path.join(run_dir, "out"), os.path.join(run_dir, "logs")
        os.makedirs(logs)
        env["SOAK_LOGS"] = logs
        env["SOAK_PHASE_DIR"] = logs if args.phase_log else ""
        cmd = command(args, nranks, out_dir, logs, 100000 if kill else args.steps, preload)
        stdin = subprocess.DEVNULL if args.stdin == "devnull" else None
        t = time.perf_counter()
        p = subprocess.Popen(cmd, stdin=stdin, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True, env=env, cwd=ROOT, start_new_session=True)
        timed_out = False
        delay = rng.uniform(*args.kill_after) if kill else args.timeout
        try:
            out, err = p.communicate(timeout=delay)
        except subprocess.TimeoutExpired:
            for q in descendants(p.pid):      # mpirun and its ranks, at once
                try:
                    os.kill(q, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            out, err = p.communicate()
            timed_out = not kill
        dt = time.perf_counter() - t
        i += 1
        after_kill, prev_killed = prev_killed, kill
        if kill:
            killed += 1
            if args.verbose:
                print(f"run {i - 1:4d}  {nranks} rank(s)  killed after {delay:.2f} s "
                      f"(rc {p.returncode})", flush=True)
            shutil.rmtree(run_dir, ignore_errors=True)
            continue
        counted += 1
        ok = p.returncode == 0 and not timed_out
        if ok:
            if args.verbose:
                print(f"run {i - 1:4d}  {nranks} rank(s)  ok  {dt:.2f} s", flush=True)
            shutil.rmtree(run_dir, ignore_errors=True)
            continue
        failures += 1
        kind = classify(p.returncode, timed_out, out, err, logs, out_dir)
        kinds[kind] += 1
        keep = os.path.join(args.keep, f"run-{i - 1:04d}")
        shutil.rmtree(keep, ignore_errors=True)
        shutil.copytree(logs, keep)
        with open(os.path.join(keep, "mpirun.stdout"), "w") as f:
            f.write(out)
        with open(os.path.join(keep, "mpirun.stderr"), "w") as f:
            f.write(err)
        with open(os.path.join(keep, "info.txt"), "w") as f:
            f.write(f"command: {shlex.join(cmd)}\nranks: {nranks}\nrc: {p.returncode}\n"
                    f"kind: {kind}\nseconds: {dt:.2f}\nafter a killed run: {after_kill}\n"
                    f"run directory: {os.listdir(out_dir) if os.path.isdir(out_dir) else None}\n")
        print(f"run {i - 1:4d}  {nranks} rank(s)  FAILED  {kind}  ({dt:.2f} s"
              f"{', after a killed run' if after_kill else ''}) -> {keep}",
              flush=True)
        shutil.rmtree(run_dir, ignore_errors=True)
        if args.stop_after and failures >= args.stop_after:
            break
    shutil.rmtree(base, ignore_errors=True)
    wall = time.perf_counter() - t0
    detail = ", ".join(f"{k}: {n}" for k, n in kinds.most_common())
    opts = " ".join(o for o, on in (("direct-stderr", args.direct_stderr),
                                    ("phase-log", args.phase_log),
                                    ("exit-trace", args.exit_trace)) if on)
    print(f"soak: {failures} failures of {counted} runs ({detail}{'; ' if detail else ''}"
          f"{killed} killed runs, ranks {' '.join(map(str, args.ranks))}"
          f"{', ' + opts if opts else ''}, {wall:.0f} s)", flush=True)
    return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
