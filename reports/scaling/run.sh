#!/usr/bin/env bash
# Reproduces reports/scaling/: the volume (outside the repository), PASSES
# passes of the sweep into one CSV (each pass adds one run per configuration:
# the repeats the report takes the median over), then the report.
#   reports/scaling/run.sh                 # from the repository root
# Environment: VENV (/tmp/venv), PASSES (3), VOLUME (/tmp/perlin-128.h5), APPEND,
# and sweep.sh's RANKS, RESOLUTIONS, FRAMES (frames per run).
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
venv=${VENV:-/tmp/venv}
vol=${VOLUME:-/tmp/perlin-128.h5}
csv=$here/perlin-128.csv
if [ -e "$csv" ] && [ -z "${APPEND:-}" ]; then
  echo "$csv exists: remove it, or APPEND=1 to add more runs to it" >&2; exit 1
fi
[ -f "$vol" ] || "$venv/bin/miniapp-inputs" perlin --dims 128 128 128 --seed 1 -o "$vol"
for pass in $(seq "${PASSES:-3}"); do
  echo "pass $pass" >&2
  RENDER=$venv/bin/miniapp-render LAUNCH=$venv/bin/mpiexec \
  RANKS=${RANKS:-"1 2 4 8"} RESOLUTIONS=${RESOLUTIONS:-"16 32 64"} FRAMES=${FRAMES:-2} \
    "$here/../../scaling/sweep.sh" "$here/perlin-128.toml" "$csv" --set "volume.file=\"$vol\""
done
"$venv/bin/miniapp-report" "$csv" -o "$here" --title "128³ Perlin noise, 256² image, PoCL on 2 CPU cores"
