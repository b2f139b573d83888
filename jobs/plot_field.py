"""Picture of one output of a run's field series (fields.h5), without ParaView.

    .venv/bin/python jobs/plot_field.py results/dfg_2d2 [--field vorticity] [--step N]
        [--range -50 50] [--xlim 0 2.2] [--ylim 0 0.41] [--out picture.png]

The field is vorticity, pressure, speed (|velocity|), u or v; the step defaults to the last output.
"""
import argparse
import os

import h5py
import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.tri as mtri  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir")
    ap.add_argument("--field", default="vorticity",
                    choices=["vorticity", "pressure", "speed", "u", "v"])
    ap.add_argument("--step", type=int, default=None)
    ap.add_argument("--range", type=float, nargs=2, default=None)
    ap.add_argument("--xlim", type=float, nargs=2, default=None)
    ap.add_argument("--ylim", type=float, nargs=2, default=None)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()

    with h5py.File(os.path.join(a.run_dir, "fields.h5"), "r") as f:
        steps = sorted(int(k[5:]) for k in f if k.startswith("step_"))
        if not steps:
            raise SystemExit(f"{a.run_dir}/fields.h5 holds no outputs (set output.every)")
        step = steps[-1] if a.step is None else a.step
        g = f[f"step_{step:08d}"]
        pts, cells = f["mesh/points"][...], f["mesh/cells"][...]
        t = float(g.attrs["time"])
        vel = g["velocity"][...]
        val = {"vorticity": lambda: g["vorticity"][...], "pressure": lambda: g["pressure"][...],
               "speed": lambda: np.linalg.norm(vel[:, :2], axis=1), "u": lambda: vel[:, 0],
               "v": lambda: vel[:, 1]}[a.field]()

    tri = mtri.Triangulation(pts[:, 0], pts[:, 1], cells)
    w = pts[:, 0].max() - pts[:, 0].min() if a.xlim is None else a.xlim[1] - a.xlim[0]
    h = pts[:, 1].max() - pts[:, 1].min() if a.ylim is None else a.ylim[1] - a.ylim[0]
    fig, ax = plt.subplots(figsize=(10, max(1.8, 10 * h / w) + 0.6))
    lo, hi = a.range if a.range else (None, None)
    if a.range is None and a.field == "vorticity":
        hi = np.percentile(np.abs(val), 98)
        lo = -hi
    cmap = "RdBu_r" if a.field in ("vorticity", "pressure", "v") else "viridis"
    im = ax.tripcolor(tri, val, shading="gouraud", cmap=cmap, vmin=lo, vmax=hi)
    ax.set_aspect("equal")
    if a.xlim:
        ax.set_xlim(*a.xlim)
    if a.ylim:
        ax.set_ylim(*a.ylim)
    ax.set_title(f"{os.path.basename(os.path.abspath(a.run_dir))}: {a.field} at t = {t:.3f} "
                 f"(step {step})")
    fig.colorbar(im, ax=ax, shrink=0.8, pad=0.01)
    fig.tight_layout()
    out = a.out or os.path.join(a.run_dir, f"{a.field}_{step:08d}.png")
    fig.savefig(out, dpi=120)
    print(out)


if __name__ == "__main__":
    main()
