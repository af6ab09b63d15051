#!/bin/sh
# The 256^3 measurement of reports/composite/README.md: 8 ranks (or RANKS), 512x512,
# each compositor, one CSV.  Usage: reports/composite/run.sh VOLUME.h5 OUT.csv [RANKS]
#   (make VOLUME.h5 with: miniapp-inputs perlin --dims 256 256 256 --seed 1 -o VOLUME.h5)
set -e
vol=$1; out=$2; np=${3:-8}
here=$(dirname "$0")/../..
bin=$(dirname "$(command -v miniapp-render)")
for m in direct-send binary-swap "radix-k 8" "radix-k 4"; do
  set -- $m
  "$bin/mpiexec" -n "$np" "$bin/miniapp-render" "$here/inputs/default.toml" \
    --set "volume.file=\"$vol\"" \
    --set "camera.position=[600.0, 440.0, 680.0]" --set "camera.look_at=[127.5, 127.5, 127.5]" \
    --set "light.position=[-240.0, 560.0, 160.0]" \
    --set camera.width=512 --set camera.height=512 \
    --set "composite.method=\"$1\"" --set "composite.radix=${2:-8}" \
    --repeat 4 --timings "$out" --output /tmp/composite-$1${2:-}.npy
done
