#!/usr/bin/env bash
# One pfem2mpi run on a SLURM cluster; the rank count is a parameter of sbatch:
#
#   sbatch --ntasks=16 --time=12:00:00 jobs/slurm.sh cases/dfg_2d2.toml results/dfg_n16 [extra args]
#
# - Resumes by itself: if the run directory already has a checkpoint, the run continues from the
#   newest one (--restart latest), on whatever number of ranks this job has.
# - Stops cleanly before the job's time limit: --max-wall-time is the allocation's time left
#   minus MARGIN seconds (default 300), so a checkpoint is written in time; with REQUEUE=1 the
#   job then requeues itself (sbatch --requeue) until the case's end time is reached.
# - A strong-scaling series: for n in 1 2 4 8 16 32; do sbatch --ntasks=$n jobs/slurm.sh CASE results/strong_n$n --steps 500; done
#   then collect with: python jobs/scaling.py ... or read results/strong_n*/summary.json.
#
#SBATCH --job-name=pfem2mpi
#SBATCH --output=%x-%j.out
#SBATCH --signal=B:USR1@120        # a second safety net: SIGUSR1 two minutes before the end
set -euo pipefail

CASE=${1:?usage: sbatch --ntasks=N jobs/slurm.sh CASE.toml RUN_DIR [pfem2mpi arguments]}
OUT=${2:?usage: sbatch --ntasks=N jobs/slurm.sh CASE.toml RUN_DIR [pfem2mpi arguments]}
shift 2
MARGIN=${MARGIN:-300}
REQUEUE=${REQUEUE:-0}
cd "${SLURM_SUBMIT_DIR:-$(pwd)}"
PY=${PY:-.venv/bin/python}                # the venv made by setup.sh (run it once on a login node)
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1

# time left in this allocation, in seconds (squeue prints [days-]hours:minutes:seconds)
left=$(squeue -h -j "$SLURM_JOB_ID" -o %L 2>/dev/null || echo "")
secs=""
if [[ -n "$left" && "$left" != "UNLIMITED" ]]; then
  d=0; t=$left
  if [[ $t == *-* ]]; then d=${t%%-*}; t=${t#*-}; fi
  IFS=: read -r -a p <<< "$t"
  while (( ${#p[@]} < 3 )); do p=(0 "${p[@]}"); done
  secs=$(( d * 86400 + 10#${p[0]} * 3600 + 10#${p[1]} * 60 + 10#${p[2]} - MARGIN ))
fi

args=("$CASE" --out "$OUT")
[[ -n "$secs" && $secs -gt 60 ]] && args+=(--max-wall-time "$secs")
# continue from the newest checkpoint; without one (a first job, or one that died before its
# first checkpoint) start afresh, replacing what such a job left
if ls "$OUT"/checkpoints/ckpt_*.h5 >/dev/null 2>&1; then args+=(--restart latest); else args+=(--overwrite); fi

echo "pfem2mpi on $SLURM_NTASKS ranks: ${args[*]} $*"
set +e
srun --kill-on-bad-exit=1 "$PY" -m pfem2mpi "${args[@]}" "$@"
status=$?
set -e

# stopped by the wall-time limit (status 0, summary says so): requeue if asked to
if [[ $status -eq 0 && $REQUEUE -eq 1 ]] && grep -q '"stopped": "--max-wall-time' "$OUT/summary.json"; then
  echo "stopped before the time limit; requeueing"
  scontrol requeue "$SLURM_JOB_ID"
fi
exit $status
