"""miniapp-report T.csv [T2.csv ...] -o OUTDIR: the paper's figures from timings CSVs.

    miniapp-report reports/scaling/perlin-128.csv -o reports/scaling --title "128^3 Perlin"

Reads the CSVs that `miniapp-render --timings` (and scaling/sweep.sh) append,
splits them into runs (repeats of one configuration are kept apart and
reduced by the median), and writes to OUTDIR:

  summary.csv         one row per configuration: slowest-rank seconds per phase
                      (median over runs), frame times, exchange bytes, imbalance
  summary.md          the same as a short Markdown table (ms), and one of compositing;
                      dims, blocks, traversal, shading, image, device and method
                      get a column where they vary among the rows
  composite.png       composite time and bytes per rank against ranks, per
                      composite.method (and radix-k's k)
  shadow_phases.png   Figure 5 analogue: shadow.local / exchange / global per
                      (resolution, ranks, exchange), render + composite beside
  scaling.png         Figure 6 analogue: frame 0 total and the amortised
                      render + composite against ranks at one resolution
  exchange_bytes.png  bytes sent per rank per exchange mode, with the paper's N
  imbalance.png       slowest / median rank per phase, and the waits

Exit status 0, or 1 with one line on stderr for bad input or usage.
"""

from __future__ import annotations

import argparse
import sys

PROG = "miniapp-report"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="\n".join(__doc__.splitlines()[2:]))
    p.add_argument("csv", nargs="+", help="timings CSV(s) from miniapp-render --timings")
    p.add_argument("-o", "--out-dir", required=True, metavar="OUTDIR",
                   help="where summary.csv, summary.md and the PNGs go")
    p.add_argument("--title", help="title of the figures and of summary.md")
    p.add_argument("--resolution", metavar="N|LxWxH",
                   help="shadow resolution of the scaling and imbalance figures "
                        "(default 64^3 when measured, as the paper's Figure 6)")
    # Studies (issue 9): the extra figures, the export and a stamped README.md.
    p.add_argument("--study", action="store_true",
                   help="also spread.png (medians, min-max over repeats, ideal line), "
                        "timings.hatchet.json (Hatchet/Thicket literal) and a README.md "
                        "showing every figure with its numbers, machine and versions stamped")
    p.add_argument("--figure9", metavar="DIR", help="with --study: a miniapp-sweep --figure9 "
                   "folder: figure9.png (PSNR/SSIM against exact, close-ups) and speed_error.png")
    p.add_argument("--notes", metavar="FILE.md", help="with --study: Markdown appended to README.md")
    return p


def main(argv=None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:                 # usage errors: 1, --help: 0
        return 1 if e.code else 0
    from miniapp.errors import MiniappError
    from miniapp.report import write_report
    try:
        if args.study or args.figure9:
            from miniapp.report import write_study
            notes = open(args.notes).read() if args.notes else ""
            written = write_study(args.csv, args.out_dir, args.title, args.resolution,
                                  args.figure9, extra_md=notes)
        else:
            written = write_report(args.csv, args.out_dir, args.title, args.resolution)
    except MiniappError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 1
    except OSError as e:
        print(f"{PROG}: error: {e.filename or args.out_dir}: {e.strerror or e}", file=sys.stderr)
        return 1
    for w in written:
        print(f"{PROG}: wrote {w}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
