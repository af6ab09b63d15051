"""miniapp-inputs: make, import, split and inspect input volumes."""

from __future__ import annotations

import argparse
import sys

import numpy as np

from .. import inputs, volume
from ..errors import MiniappError


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="miniapp-inputs", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)

    p = sub.add_parser("perlin", help="fractal Perlin noise volume")
    p.add_argument("--dims", type=int, nargs=3, required=True, metavar=("NX", "NY", "NZ"))
    p.add_argument("--seed", type=int, required=True)
    p.add_argument("-o", "--output", required=True, metavar="FILE.h5")
    p.add_argument("--octaves", type=int, default=4)
    p.add_argument("--frequency", type=float, default=4.0,
                   help="noise periods across the longest axis (default 4)")
    p.add_argument("--dtype", choices=("float32", "float16", "uint8"), default="float32")
    p.add_argument("--format", choices=("dataset", "vtkhdf"), default="dataset")
    p.add_argument("--gzip", action="store_true", help="gzip-compress (32^3 chunks)")
    p.add_argument("--shuffle", action="store_true", help="byte shuffle before gzip")

    p = sub.add_parser("raw", help="import NAME_NXxNYxNZ_DTYPE.raw")
    p.add_argument("raw", metavar="FILE.raw")
    p.add_argument("-o", "--output", required=True, metavar="FILE.h5")
    p.add_argument("--dims", type=int, nargs=3, metavar=("NX", "NY", "NZ"))
    p.add_argument("--dtype", choices=tuple(inputs.RAW_DTYPES))
    p.add_argument("--spacing", type=float, nargs=3, metavar=("SX", "SY", "SZ"))

    p = sub.add_parser("split", help="split a volume into pre-partitioned blocks")
    p.add_argument("input", metavar="IN.h5")
    p.add_argument("--dataset", default="/data")
    p.add_argument("--blocks", type=int, nargs=3, required=True, metavar=("BX", "BY", "BZ"))
    p.add_argument("-o", "--output", required=True,
                   help="OUT.h5, or with --per-file a folder or a pattern with {rank}")
    p.add_argument("--per-file", action="store_true", help="one file per block")

    p = sub.add_parser("info", help="describe a volume")
    p.add_argument("file", metavar="FILE.h5", help="an HDF5 file or a glob of block files")
    p.add_argument("--dataset", default="/data")
    return ap


def _min_max(path, dataset, info):
    """Min and max of the finite values, and the non-finite count, a z-slab at a time."""
    nx, ny, nz = info.dims
    step = max(1, (16 << 20) // (nx * ny))
    lo, hi, bad = np.inf, -np.inf, 0
    for z0 in range(0, nz, step):
        a = volume.read_extent(path, dataset, (0, 0, z0), (nx - 1, ny - 1, min(z0 + step, nz) - 1))
        bad += volume.count_nonfinite(a)
        fin = a[np.isfinite(a)]
        if fin.size:
            lo, hi = min(lo, float(fin.min())), max(hi, float(fin.max()))
    return lo, hi, bad


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.cmd == "perlin":
            info = inputs.write_perlin(args.output, args.dims, args.seed, octaves=args.octaves,
                                       frequency=args.frequency, dtype=args.dtype,
                                       fmt=args.format, compression="gzip" if args.gzip else None,
                                       shuffle=args.shuffle)
            print(f"wrote {args.output}: {'x'.join(map(str, info.dims))} {info.dtype} "
                  f"Perlin noise (seed {args.seed}, {info.layout})")
        elif args.cmd == "raw":
            info = inputs.import_raw(args.raw, args.output, dims=args.dims, dtype=args.dtype,
                                     spacing=args.spacing)
            print(f"wrote {args.output}:/data: {'x'.join(map(str, info.dims))} {info.dtype}, "
                  f"spacing {list(info.spacing)}")
        elif args.cmd == "split":
            path, ds = inputs.write_blocks(args.input, args.dataset, args.output,
                                           blocks=args.blocks, per_file=args.per_file)
            n = int(np.prod(args.blocks))
            print(f"wrote {n} blocks: file = \"{path}\", dataset = \"{ds}\"")
        else:
            info = volume.volume_info(args.file, args.dataset)
            lo, hi, bad = _min_max(args.file, args.dataset, info)
            print(f"{args.file}:{args.dataset} ({info.layout})\n"
                  f"  dims    {' x '.join(map(str, info.dims))} (nx ny nz), {info.dtype}\n"
                  f"  origin  {list(info.origin)}\n"
                  f"  spacing {list(info.spacing)}\n"
                  f"  range   [{lo:g}, {hi:g}]" + (f", {bad} non-finite values" if bad else ""))
    except MiniappError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
