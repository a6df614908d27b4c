"""`python3 -m reach`: bounds of a built-in example network over a box, with every domain.

The example is a fixed 15-32-32-5 ReLU network (the size of STAR's forward model) drawn from a
fixed seed; the box is [-0.1, 0.1]^15 around a fixed point. Also checks each bound against
sampled and gradient-searched outputs, and prints the widest exact-vs-bound gap it saw.
"""

from __future__ import annotations

import argparse
import sys
import time

import torch

from . import DOMAINS, Box, get_domain
from .testing import candidate_points, random_network


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python3 -m reach", description=__doc__.splitlines()[0])
    ap.add_argument("--half-width", type=float, default=0.1, help="half-width of the input box (default 0.1)")
    ap.add_argument("--dtype", choices=["float64", "float32"], default="float64")
    args = ap.parse_args(argv)
    if not args.half_width >= 0:
        ap.error(f"--half-width must be >= 0, got {args.half_width}")
    net = random_network([15, 32, 32, 5], seed=0)
    c = torch.linspace(-0.5, 0.5, 15, dtype=torch.float64)
    box = Box(c - args.half_width, c + args.half_width)
    pts = torch.cat(list(candidate_points(net, box, samples=4096, seed=0).values()))
    y = net(pts)
    seen_lo, seen_hi = y.min(0).values, y.max(0).values
    dtype = getattr(torch, args.dtype)
    print(f"network {net}, box [c - {args.half_width:g}, c + {args.half_width:g}]^15, bounds in {args.dtype}, sound mode")
    print(f"outputs seen over {len(pts)} sampled and gradient-searched inputs: mean width {float((seen_hi - seen_lo).mean()):.4f}")
    print(f"{'domain':<14} {'mean width':>11} {'vs seen':>8} {'ms':>8}   output 0 bounds")
    for name in sorted(DOMAINS):
        try:
            dom = get_domain(name, dtype=dtype)
            t0 = time.perf_counter()
            out = dom.run(net, box).output
            ms = 1e3 * (time.perf_counter() - t0)
        except ImportError as e:  # an optional solver is missing
            print(f"{name:<14} unavailable: {e}")
            continue
        ok = bool((out.lower <= seen_lo).all() and (out.upper >= seen_hi).all())
        w = float((out.upper - out.lower).mean())
        print(f"{name:<14} {w:>11.4f} {w / float((seen_hi - seen_lo).mean()):>7.2f}x {ms:>8.2f}   "
              f"[{out.lower[0].item():.4f}, {out.upper[0].item():.4f}]{'' if ok else '  UNSOUND'}")
        if not ok:
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
