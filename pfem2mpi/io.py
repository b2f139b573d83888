"""The run directory: resolved case, force histories (CSV), summary.json and a force plot; reading
back the final fields (fields.h5, written by all ranks in xdmf.py).

Only rank 0 writes.  Files are written to a temporary name and renamed, and the force CSVs are
flushed every step, so an interrupted run leaves complete files behind.
"""
import contextlib
import csv
import glob
import json
import os

from .config import to_toml
from .parallel import RunError

FORCE_HEADER = {2: ["step", "time", "fx", "fy", "cd", "cl"],
                3: ["step", "time", "fx", "fy", "fz", "cd", "cl", "cz"]}


def check_writable(out_dir):
    """Create the run directory (rank 0); raises RunError naming the path if it cannot be written."""
    try:
        os.makedirs(out_dir, exist_ok=True)
        ck = os.path.join(out_dir, "checkpoints")
        if os.path.exists(ck) and not os.path.isdir(ck):
            raise RunError(f"the output folder {out_dir!r} has a file named checkpoints, where "
                           "the run writes its checkpoint folder")
        probe = os.path.join(out_dir, ".write-test")
        with open(probe, "w") as f:
            f.write("ok")
        os.remove(probe)
    except OSError as e:
        raise RunError(f"the output folder {out_dir!r} cannot be written: {e.strerror or e}") from None


# what a run writes into its directory (and its checkpoints/ckpt_*.h5)
RUN_FILES = ("case.toml", "steps.csv", "pressure.csv", "summary.json", "fields.h5", "fields.xdmf",
             "particles.h5", "particles.xdmf", "forces.png")


def earlier_run(out_dir):
    """The files of a run already in out_dir (names relative to it)."""
    found = [f for f in RUN_FILES if os.path.exists(os.path.join(out_dir, f))]
    for pattern in ("forces_*.csv", os.path.join("checkpoints", "ckpt_*.h5*")):
        found += sorted(os.path.relpath(p, out_dir) for p in glob.glob(os.path.join(out_dir, pattern)))
    return found


def claim(out_dir, overwrite, case_file=None, continue_step=None):
    """Create the run directory (rank 0), before anything else of a run; returns the files that
    prepare removes once the starting state is read.  A new run does not write over an earlier
    one (its checkpoints would outrank the new ones, its logs would be cut): refused unless
    `overwrite`, which removes the earlier run's files.  A restart from step `continue_step` of
    the folder's own checkpoints removes its checkpoints after that step (the rows and fields
    after it are dropped too: that stretch is run again), so that none outranks the new ones.
    The case file itself is never the run's case.toml (which the run replaces with the resolved
    case)."""
    check_writable(out_dir)
    mine = os.path.join(out_dir, "case.toml")
    if case_file and os.path.isfile(case_file) and os.path.exists(mine) and os.path.samefile(case_file, mine):
        raise RunError(f"the case file {case_file!r} is the output folder's case.toml, which a run "
                       "replaces with the resolved case: give another --out")
    if continue_step is not None:
        from .checkpoint import complete
        return [p for step, p in complete(out_dir) if step > continue_step]
    found = earlier_run(out_dir)
    if found and not overwrite:
        shown = ", ".join(found[:4]) + (f" and {len(found) - 4} more" if len(found) > 4 else "")
        raise RunError(f"the output folder {out_dir!r} holds an earlier run ({shown}): continue it "
                       "with --restart latest, give another --out, or add --overwrite to replace it")
    return [os.path.join(out_dir, f) for f in found]


def prepare(out_dir, case, remove=()):
    """Check the run directory, remove the files `remove` (claim's paths) and write the resolved
    case into it (rank 0)."""
    check_writable(out_dir)
    for path in remove:
        if os.path.exists(path):
            os.remove(path)
    write_atomic(os.path.join(out_dir, "case.toml"), to_toml(case))


@contextlib.contextmanager
def replacing(path, suffix=".tmp"):
    """Yields a temporary name that becomes `path` when the block ends; if the block fails
    (a full disk) the temporary file is removed and `path` keeps what it held."""
    tmp = path + suffix
    try:
        yield tmp
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    os.replace(tmp, path)


def write_atomic(path, text):
    with replacing(path) as tmp, open(tmp, "w") as f:
        f.write(text)


class CsvLog:
    """A CSV file with a header, one row per step, flushed every row.  `rows` (e.g. from a
    checkpoint) are written first, so a restarted run continues the file without a duplicate
    or a missing row."""

    def __init__(self, path, header, ints, rows=None):
        self.path, self.header, self.ints = path, header, ints
        self.rows = []
        with replacing(path) as tmp, open(tmp, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(header)
            for r in rows if rows is not None else []:
                w.writerow(self._fmt(r))
                self.rows.append(self._typed(r))
        self.f = open(path, "a", newline="")
        self.w = csv.writer(self.f)

    def _typed(self, row):
        return [int(v) if i in self.ints else float(v) for i, v in enumerate(row)]

    def _fmt(self, row):
        return [str(int(v)) if i in self.ints else repr(float(v)) for i, v in enumerate(row)]

    def add(self, *row):
        self.rows.append(self._typed(row))
        self.w.writerow(self._fmt(row))
        self.f.flush()

    def close(self):
        self.f.close()


def ForceLog(out_dir, boundary, rows=None, dim=2):
    """forces_<boundary>.csv: step,time,fx,fy,cd,cl (3D: step,time,fx,fy,fz,cd,cl,cz)."""
    return CsvLog(os.path.join(out_dir, f"forces_{boundary}.csv"), FORCE_HEADER[dim], {0}, rows)


def PressureLog(out_dir, n, rows=None):
    """pressure.csv: step,time,p_0,...,p_{n-1}[,dp]: the pressure at forces.pressure_points
    (dp = p_0 - p_1 when there are two)."""
    header = ["step", "time"] + [f"p_{k}" for k in range(n)] + (["dp"] if n == 2 else [])
    return CsvLog(os.path.join(out_dir, "pressure.csv"), header, {0}, rows)


def StepLog(out_dir, rows=None):
    """steps.csv: step,time,cfl_max,cfl_mean,particles for every step."""
    return CsvLog(os.path.join(out_dir, "steps.csv"),
                  ["step", "time", "cfl_max", "cfl_mean", "particles"], {0, 4}, rows)


def read_forces(path):
    """Columns of a force CSV as a dict of lists."""
    with open(path) as f:
        r = csv.DictReader(f)
        rows = list(r)
        names = r.fieldnames
    return {k: [float(row[k]) for row in rows] for k in names}


def write_summary(out_dir, summary):
    write_atomic(os.path.join(out_dir, "summary.json"), json.dumps(summary, indent=2) + "\n")


def plot_forces(out_dir, logs):
    """forces.png: cd and cl against time for every force boundary."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    for name, log in logs.items():
        t = [r[1] for r in log.rows]
        ax[0].plot(t, [r[4] for r in log.rows], label=name)
        ax[1].plot(t, [r[5] for r in log.rows], label=name)
    ax[0].set_ylabel("$c_D$")
    ax[1].set_ylabel("$c_L$")
    ax[1].set_xlabel("time")
    ax[0].legend()
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    path = os.path.join(out_dir, "forces.png")
    try:
        with replacing(path, ".tmp.png") as tmp:
            fig.savefig(tmp, dpi=110)
    finally:
        plt.close(fig)


def read_fields(run_dir, step=None):
    """The nodal fields of one output of a run's fields.h5 (the last one, i.e. the final fields,
    by default) in the mesh (file) numbering: dict of points (N, 2), cells (Nc, 3),
    velocity (N, 2), pressure (N,), vorticity (N,), time, step.  Serial: any one process."""
    import h5py
    with h5py.File(os.path.join(run_dir, "fields.h5"), "r") as f:
        steps = sorted(int(g[5:]) for g in f if g.startswith("step_"))
        if not steps:
            raise ValueError(f"{run_dir}/fields.h5 holds no fields")
        step = steps[-1] if step is None else step
        if step not in steps:
            raise ValueError(f"{run_dir}/fields.h5 has no output of step {step}; it has steps "
                             f"{steps[:5]}{' ...' if len(steps) > 5 else ''}")
        g = f[f"step_{step:08d}"]
        return {"points": f["mesh/points"][...], "cells": f["mesh/cells"][...],
                "velocity": g["velocity"][:, :f["mesh/points"].shape[1]], "pressure": g["pressure"][...],
                "vorticity": g["vorticity"][...], "time": float(g.attrs["time"]),
                "step": int(g.attrs["step"])}


def probe(fields, xy):
    """P1 interpolation of the saved nodal fields at points xy (m, d); NaN outside the mesh.
    Returns (velocity (m, d), pressure (m,))."""
    import numpy as np
    from .simplex import cell_geometry
    pts, cells = fields["points"], fields["cells"]
    d = pts.shape[1]
    _, bary, _, _ = cell_geometry(pts, cells)
    out_v = np.full((len(xy), d), np.nan)
    out_p = np.full(len(xy), np.nan)
    for k, x in enumerate(np.asarray(xy, dtype=float)):
        lam = bary[:, :, 0] + bary[:, :, 1:] @ x
        inside = np.flatnonzero(lam.min(axis=1) >= -1e-10)
        if len(inside):
            c = inside[0]
            out_v[k] = lam[c] @ fields["velocity"][cells[c]]
            out_p[k] = lam[c] @ fields["pressure"][cells[c]]
    return out_v, out_p
