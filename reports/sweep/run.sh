#!/usr/bin/env bash
# Reproduces reports/sweep/: the laptop sweep (data sets generated into
# sweep-data/laptop, outside git), the Figure 9 images, the MPI benchmark and
# the model, then the report. Resumable: what is done is not run again, so
# with the committed results it only redraws the report from them; FRESH=1
# first removes them (laptop.csv, figure9/, model/; `git checkout
# reports/sweep` restores them) and measures everything on this machine.
#   reports/sweep/run.sh            # from the repository root, after the README's install
#   FRESH=1 reports/sweep/run.sh    # measure it all again (~20 minutes here)
set -euo pipefail
cd "$(dirname "$0")/../.."
bin=${VENV:-.venv}/bin
here=reports/sweep
if [ "${FRESH:-0}" = 1 ]; then
    rm -rf "$here/laptop.csv" "$here/laptop.csv.lock" "$here/figure9" "$here/model"
fi
"$bin/miniapp-sweep" scaling/laptop.toml --local -o $here/laptop.csv "$@"
"$bin/miniapp-sweep" scaling/laptop.toml --figure9 $here/figure9 "$@"
"$bin/miniapp-sweep" scaling/laptop.toml --model $here/model --csv $here/laptop.csv "$@"
"$bin/miniapp-report" $here/laptop.csv -o $here --study --figure9 $here/figure9 \
  --notes $here/reading.md --title "Laptop sweep: four data sets, 1-4 ranks, PoCL (one thread per rank) on 2 shared cores"
