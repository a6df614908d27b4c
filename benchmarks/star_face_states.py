"""Which finished STAR/GARA runs a change of box membership on faces can touch: for each run, the
Commander transitions it stored (start and end states, from checkpoint.pt) that lie exactly on an
internal face of a box of any of its partitions (snapshots/*/partition.json and the final one).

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
import glob
import json
import sys
from pathlib import Path

import numpy as np
import torch


def face_states(run: Path) -> tuple[int, int, dict]:
    """(stored states, internal faces seen, {(dim, value): states on that face})."""
    ck = torch.load(run / "checkpoint.pt", weights_only=True, map_location="cpu")
    store = ck["agent"]["store"]
    n = int(store["size"])
    pts = np.concatenate([np.asarray(store[k]["__ndarray__"])[:n] for k in ("psi", "psi_next")])
    faces = set()
    for f in sorted(glob.glob(str(run / "snapshots" / "*" / "partition.json"))) + [str(run / "partition.json")]:
        p = json.loads(Path(f).read_text())
        low, high = p["low"], p["high"]
        for b in p["boxes"]:
            for k in range(len(low)):
                faces.update((k, v) for v in (b["lower"][k], b["upper"][k]) if low[k] < v < high[k])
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
        n, f, hits = face_states(r)
        on = ", ".join(f"psi[{k}] = {v:g}: {c}" for (k, v), c in hits.items()) or "none"
        print(f"{r.name}: {n} stored states, {f} internal faces, states on a face: {on}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
