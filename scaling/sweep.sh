#!/usr/bin/env bash
# The paper's study (section 4): shadow-volume resolution x ranks, strong
# scaling on a fixed volume, every sub-phase of every rank appended to one CSV.
#
#   scaling/sweep.sh SCENE.toml OUT.csv            # on a workstation (mpiexec)
#   sbatch -N 4 --ntasks-per-node=8 scaling/sweep.sh SCENE.toml OUT.csv   # under Slurm (srun)
#
# Under sbatch the script runs from Slurm's spool copy, so the repository (for
# .venv/bin) is MINIAPP_ROOT when set, else the folder of the script as
# submitted (scontrol show job), else SLURM_SUBMIT_DIR when it holds .venv.
# Environment: RANKS (default "1 2 4 8"), RESOLUTIONS ("32 64 128 256"),
# EXCHANGES ("allreduce allgather exit-faces"), FRAMES (frames per run, passed
# as --repeat: the same camera each frame, the shadow volume reused: 3), RUNS (runs per configuration, for medians: 1),
# LAUNCH (srun when SLURM_JOB_ID is set, else mpiexec from the virtual
# environment), RENDER (miniapp-render of the virtual environment).
#SBATCH --job-name=miniapp-sweep
#SBATCH --time=01:00:00
set -euo pipefail
scene=${1:?usage: sweep.sh SCENE.toml OUT.csv [--set k=v ...]}
out=${2:?usage: sweep.sh SCENE.toml OUT.csv [--set k=v ...]}
shift 2
here=$(cd "$(dirname "$0")/.." && pwd)
if [ -n "${MINIAPP_ROOT:-}" ]; then here=$MINIAPP_ROOT
elif [ -n "${SLURM_JOB_ID:-}" ] && [ ! -d "$here/.venv/bin" ]; then
  # $0 is Slurm's copy in its spool folder: find the submitted script instead.
  cmd=$(scontrol show job "$SLURM_JOB_ID" 2>/dev/null | sed -n 's/^ *Command=\([^ ]*\).*/\1/p' | head -1 || true)
  if [ -n "$cmd" ] && [ -d "$(dirname "$cmd")/../.venv/bin" ]; then here=$(cd "$(dirname "$cmd")/.." && pwd)
  elif [ -d "${SLURM_SUBMIT_DIR:-}/.venv/bin" ]; then here=$SLURM_SUBMIT_DIR
  else echo "sweep.sh: cannot find the repository (its .venv) from Slurm's copy of the script; set MINIAPP_ROOT" >&2; exit 2
  fi
fi
render=${RENDER:-$here/.venv/bin/miniapp-render}
if [ -n "${SLURM_JOB_ID:-}" ]; then launch=${LAUNCH:-srun}; nflag=-n
else launch=${LAUNCH:-$here/.venv/bin/mpiexec}; nflag=-n; fi
for p in ${RANKS:-1 2 4 8}; do
  for r in ${RESOLUTIONS:-32 64 128 256}; do
    for x in ${EXCHANGES:-allreduce allgather exit-faces}; do
      [ "$p" = 1 ] && [ "$x" != allreduce ] && continue   # one rank exchanges nothing
      for run in $(seq "${RUNS:-1}"); do
        echo "ranks=$p resolution=$r exchange=$x run=$run" >&2
        $launch $nflag "$p" "$render" "$scene" "$@" \
          --set "shadow.resolution=[$r,$r,$r]" --set "shadow.exchange=$x" \
          --repeat "${FRAMES:-3}" --timings "$out" > /dev/null
      done
    done
  done
done
echo "wrote $out" >&2
