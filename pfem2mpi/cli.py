"""Command line: `python -m pfem2mpi CASE.toml [--out DIR] [--set section.key=value ...]` runs a
case; `python -m pfem2mpi check CASE.toml` validates it and says what a run would do."""
import argparse
import difflib
import os
import sys


def _rank():
    """This process's MPI rank from the launcher's environment (before MPI is initialised)."""
    for k in ("OMPI_COMM_WORLD_RANK", "PMI_RANK", "PMIX_RANK", "SLURM_PROCID"):
        if k in os.environ:
            return int(os.environ[k])
    return 0


def error_line(text):
    """One line on stderr in a single write, after whatever stdout holds: mpirun forwards the two
    streams separately, and print's separate write of the newline let a progress line land
    inside an error message ("... saved in DIRcheckpoint DIR/ckpt_... (0.1 s)")."""
    sys.stdout.flush()
    sys.stderr.write(text + "\n")
    sys.stderr.flush()


class Parser(argparse.ArgumentParser):
    """Command-line errors are printed by rank 0 only; every rank exits with status 2."""

    def error(self, message):
        if _rank() == 0:
            self.print_usage(sys.stderr)
            error_line(f"{self.prog}: error: {message}")
        sys.exit(2)


def parser():
    p = Parser(prog="python -m pfem2mpi",
                                description="Fixed-mesh PFEM-2 incompressible flow solver (MPI).")
    p.add_argument("case", help="case file (TOML)")
    p.add_argument("--out", help="run directory (default results/<case name>)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a case key, e.g. --set time.dt=0.005 (repeatable)")
    p.add_argument("--steps", type=int, default=None, help="stop after this many steps")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.add_argument("--restart", metavar="PATH|latest",
                   help="continue from a checkpoint file, or the newest one in --out ('latest')")
    p.add_argument("--max-wall-time", metavar="SECONDS|HH:MM:SS", type=wall_time,
                   help="write a checkpoint and stop before this much wall time has passed")
    p.add_argument("--allow-geo", action="store_true", help=ALLOW_GEO)
    p.add_argument("--overwrite", action="store_true",
                   help="replace an earlier run in --out (by default a new run there is refused: "
                        "continue it with --restart latest, or give another --out)")
    return p


ALLOW_GEO = ("mesh a .geo mesh.file with gmsh (a .geo file is a gmsh script, which can run shell "
             "commands: only for a file you trust)")


def wall_time(text):
    """'3600', '90:00' or '01:30:00' -> seconds."""
    try:
        parts = [float(x) for x in text.split(":")]
        if len(parts) > 3 or any(x < 0 for x in parts):
            raise ValueError
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected seconds or HH:MM:SS") from None
    sec = 0.0
    for x in parts:
        sec = 60.0 * sec + x
    return sec


def check_parser():
    p = Parser(prog="python -m pfem2mpi check",
                                description="Validate a case and its mesh and print what a run "
                                            "would do, without running it.")
    p.add_argument("case", help="case file (TOML)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    p.add_argument("--ranks", type=int, default=None,
                   help="show the METIS partition for this many ranks (default: the MPI size)")
    p.add_argument("--allow-geo", action="store_true", help=ALLOW_GEO)
    return p


def check(argv):
    args = check_parser().parse_args(argv)
    from mpi4py import MPI

    from .config import CaseError, load_case
    from .parallel import RunError, abort_on_exception, on_root
    from .preflight import describe

    comm = MPI.COMM_WORLD
    abort_on_exception(comm)
    try:
        def go():
            case = load_case(args.case, args.set)
            return describe(case, args.ranks or comm.size, args.allow_geo)
        report = on_root(comm, go)
    except (RunError, CaseError) as e:
        if comm.rank == 0:
            error_line(f"pfem2mpi check: error: {e}")
        return 2
    if comm.rank == 0:
        print(report, flush=True)
    return 0


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["check"]:
        return check(argv[1:])
    p = parser()
    args, petsc_args = p.parse_known_args(argv)
    if args.steps is not None and args.steps < 0:
        p.error(f"argument --steps: {args.steps}: expected a number of steps >= 0")
    typos = [a for a in petsc_args if a.startswith("--")]
    if typos:      # PETSc options have one dash: a double-dash unknown is a mistyped option
        p.error(f"unrecognised option(s) {' '.join(typos)}")
    ours = [o.lstrip("-") for a in p._actions for o in a.option_strings if o.startswith("--")]
    for a in petsc_args:          # -stepz 5: one of ours with one dash, PETSc's otherwise
        if a.startswith("-") and not a.startswith("--") and not a[1:2].isdigit():
            near = difflib.get_close_matches(a.lstrip("-"), ours, n=1, cutoff=0.75)
            if near:
                p.error(f"unrecognised option {a}: did you mean --{near[0]}? (options with one "
                        "dash go to PETSc)")
    # PETSc options (-vel_pc_type ..., -log_view) go to PETSc
    import petsc4py
    petsc4py.init([sys.argv[0]] + petsc_args)
    from mpi4py import MPI

    from .config import CaseError, load_case
    from .parallel import RunError, abort_on_exception, on_root

    comm = MPI.COMM_WORLD
    abort_on_exception(comm)
    if comm.rank > 0:        # only rank 0 prints: numpy's warnings (overflow in a blow-up) once
        import warnings
        warnings.simplefilter("ignore", RuntimeWarning)
    try:
        case = on_root(comm, load_case, args.case, args.set)
        case = comm.bcast(case, root=0)
        out = args.out or os.path.join("results", case["name"])
        from .run import run
        summary = run(comm, case, out, max_steps=args.steps, quiet=args.quiet,
                      restart=args.restart, max_wall_time=args.max_wall_time,
                      allow_geo=args.allow_geo, overwrite=args.overwrite)
    except (RunError, CaseError) as e:
        if comm.rank == 0:
            error_line(f"pfem2mpi: error: {e}")
        return 2
    stopped = summary.get("stopped") or ""
    if stopped.startswith("signal"):      # stopped by a signal: the conventional 128 + signal
        import signal
        return 128 + int(getattr(signal, stopped.split()[1]))
    return 0
