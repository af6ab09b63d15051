"""The cost model of reports/composite/README.md: latency alpha + bytes / beta.

    python reports/composite/model.py ALPHA_US BETA_GBS [WIDTH HEIGHT]

Per rank, dense worst case (every block covers the whole image, 16 bytes a
pixel of float RGBA), N = WIDTH x HEIGHT pixels, P ranks:

    direct send    (P - 1) alpha              + 16 N (1 - 1/P) / beta
    binary swap    log2(P) alpha              + 16 N (1 - 1/P) / beta
    radix-k        ceil(log_k P) (k - 1) alpha + 16 N (1 - 1/P) / beta
    gather (all)   (P - 1) alpha              + 16 N (1 - 1/P) / beta   at the root

(each round of binary swap halves the image a rank holds, so the bytes sum
to the same 16 N (1 - 1/P) as direct send's P - 1 pieces of N / P; radix-k's
rounds send k - 1 pieces of 1/k of what a rank holds).  Contention (direct
send's P - 1 messages arriving at once), compute and sparsity are left out.
Prints a Markdown table.
"""

import math
import sys


def model(P: int, N: int, alpha: float, beta: float, k: int = 8) -> dict:
    bw = 16 * N * (1 - 1 / P) / beta
    rounds_k = math.ceil(math.log(P, k) - 1e-12) if P > 1 else 0
    return {
        "direct-send": ((P - 1), (P - 1) * alpha + bw),
        "binary-swap": (int(math.log2(P)), int(math.log2(P)) * alpha + bw),
        f"radix-k k={k}": (rounds_k * (k - 1), rounds_k * (k - 1) * alpha + bw),
        "gather at the root": ((P - 1), (P - 1) * alpha + bw),
    }


def main(argv) -> int:
    alpha, beta = float(argv[1]) * 1e-6, float(argv[2]) * 1e9
    W, H = (int(argv[3]), int(argv[4])) if len(argv) > 4 else (2048, 2048)
    print(f"alpha = {alpha * 1e6:.2f} us, beta = {beta / 1e9:.2f} GB/s, image {W}x{H}, "
          f"16 bytes a pixel, dense worst case\n")
    print("| P | method | messages per rank | bytes per rank | predicted |")
    print("|---|---|---|---|---|")
    for P in (8, 256, 4096):
        for name, (msgs, t) in model(P, W * H, alpha, beta).items():
            b = 16 * W * H * (1 - 1 / P)
            print(f"| {P} | {name} | {msgs} | {b / 2**20:.1f} MiB | {t * 1e3:.2f} ms |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
