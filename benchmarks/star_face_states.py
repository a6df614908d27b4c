"""Which finished STAR/GARA runs a change of box membership on faces can touch: for each run, the
Commander transitions it stored (start and end states, from checkpoint.pt) that lie exactly on the
plane of an internal face of a box of any of its partitions (snapshots/*/partition.json and the
final one; a plane, not the face itself, so the test can only over-count).

    python3 benchmarks/star_face_states.py RUN [RUN ...]

Where no stored state lies on such a face, counting a state in a closed box or in the half-open
box the partition puts it in (3bc97fd, `star.refine.support`) gives the same support for every
split the run made, so the run is what it was before that change (training is deterministic per
seed). A split made and split again between two snapshots is not seen, so this is a check of the
boxes the run's snapshots kept. Prints one line per run; exit status 2 on a folder that is not a
finished run.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from star.run import SNAPSHOTS, RunDir, RunDirError
from verify.run import RunFormatError, load_partition


def face_states(run: Path) -> tuple[int, int, dict]:
    """(stored states, internal faces seen, {(dim, value): states on that face})."""
    store = RunDir(run).load_checkpoint()["agent"]["store"]
    n = int(store["size"])
    pts = np.concatenate([store[k][:n] for k in ("psi", "psi_next")])
    faces = set()
    for f in sorted((run / SNAPSHOTS).glob("*/partition.json")) + [run / "partition.json"]:
        p = load_partition(f)
        low, high = p.low.tolist(), p.high.tolist()
        for lo, hi in zip(p.boxes.lower.tolist(), p.boxes.upper.tolist()):
            for k in range(p.dim):
                faces.update((k, v) for v in (lo[k], hi[k]) if low[k] < v < high[k])
    hits = {(k, v): int((pts[:, k] == v).sum()) for k, v in sorted(faces)}
    return len(pts), len(faces), {f: c for f, c in hits.items() if c}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", type=Path, help="finished run folders (checkpoint.pt, partition.json)")
    runs = ap.parse_args(argv).runs
    bad = [r for r in runs if not (r / "checkpoint.pt").is_file() or not (r / "partition.json").is_file()]
    if bad:
        print(f"not a finished STAR/GARA run (no checkpoint.pt and partition.json): {', '.join(map(str, bad))}",
              file=sys.stderr)
        return 2
    for r in runs:
        try:
            n, f, hits = face_states(r)
        except (RunDirError, RunFormatError) as e:
            print(f"{r}: {e}", file=sys.stderr)
            return 2
        on = ", ".join(f"psi[{k}] = {v:g}: {c}" for (k, v), c in hits.items()) or "none"
        print(f"{r.name}: {n} stored states, {f} internal faces, states on a face: {on}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
