"""VNN-COMP 2022 mnist_fc through `verify vnnlib`, input splitting against ReLU splitting.

    python3 benchmarks/bench_mnist_fc.py                      # first 6 instances, 60 s, input and relu
    python3 benchmarks/bench_mnist_fc.py --first 12 --timeout 30 --splits relu auto
    python3 benchmarks/bench_mnist_fc.py --every 15 --out benchmarks/results/mnist_fc_spread.json  # 6 across the 3 nets

One process per instance and split mode (as VNN-COMP runs a verifier), the instance's listed
timeout capped at --timeout; the answer is read from the result file. `verify` itself re-checks
every `sat` counterexample with onnxruntime on the original ONNX file. The machine's load average
(os.getloadavg) is recorded before and after each run: other jobs share the cores, so times are
only comparable within one run of this script. Data: $MNIST_FC_DIR, else
shared/data/vnncomp2022/mnist_fc under a folder above the repository (gzipped as published;
decompressed into a temporary folder). Results: benchmarks/results/mnist_fc.json (--out).
"""

from __future__ import annotations

import argparse
import csv
import gzip
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def find_data() -> Path | None:
    env = os.environ.get("MNIST_FC_DIR")
    if env:
        return Path(env)
    for up in [ROOT, *ROOT.parents]:
        p = up / "shared" / "data" / "vnncomp2022" / "mnist_fc"
        if (p / "instances.csv").exists():
            return p
    return None


def unpack(src: Path, dst: Path) -> Path:
    """The file, decompressed into dst if it is gzipped (src or src.gz)."""
    gz = src if src.suffix == ".gz" else src.with_name(src.name + ".gz")
    if not gz.exists():
        return src
    out = dst / gz.name[: -len(".gz")]
    if not out.exists():
        out.write_bytes(gzip.decompress(gz.read_bytes()))
    return out


def commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    except OSError:
        return "?"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--first", type=int, default=6, help="the first N instances of instances.csv (default 6)")
    ap.add_argument("--every", type=int, default=1, help="take every K-th instance (before --first; default 1)")
    ap.add_argument("--timeout", type=float, default=60.0, help="per-instance cap in seconds (default 60)")
    ap.add_argument("--splits", nargs="+", default=["input", "relu"], help="verify vnnlib --split values")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "mnist_fc.json"))
    args = ap.parse_args(argv)
    data = find_data()
    if data is None:
        print("mnist_fc data not found (set MNIST_FC_DIR)", file=sys.stderr)
        return 2
    with open(data / "instances.csv") as f:
        instances = [row for row in csv.reader(f) if row][:: args.every][: args.first]
    rows = []
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for onnx_file, prop_file, limit in instances:
            model, prop = unpack(data / onnx_file, tmp), unpack(data / prop_file, tmp)
            timeout = min(float(limit), args.timeout)
            for split in args.splits:
                res = tmp / "result.txt"
                load_before = os.getloadavg()[0]
                t = time.perf_counter()
                p = subprocess.run([sys.executable, "-m", "verify", "vnnlib", str(model), str(prop), "--timeout",
                                    str(timeout), "--split", split, "--result", str(res), "--verbose"],
                                   capture_output=True, text=True, timeout=timeout + 120)
                wall = time.perf_counter() - t
                verdict = res.read_text().split("\n", 1)[0].strip() if res.exists() else f"no result (exit {p.returncode})"
                info = {}
                for line in p.stderr.splitlines():
                    if line.startswith("; {"):
                        info = json.loads(line[2:])
                res.unlink(missing_ok=True)
                row = {"model": onnx_file, "property": prop_file, "timeout": timeout, "split": split,
                       "result": verdict, "seconds": round(wall, 2), "domain_boxes": info.get("domain_boxes"),
                       "decided_by": info.get("decided_by"), "load_before": round(load_before, 2),
                       "load_after": round(os.getloadavg()[0], 2)}
                rows.append(row)
                print(f"{Path(onnx_file).stem:>18} {Path(prop_file).stem:>14} {split:>6} {verdict:>8} {wall:7.1f} s  "
                      f"boxes {row['domain_boxes']}  load {row['load_before']}->{row['load_after']}", flush=True)
    load1 = os.getloadavg()
    print()
    print(f"load average (1, 5, 15 min): start {tuple(round(x, 2) for x in load0)}, end {tuple(round(x, 2) for x in load1)}")
    print(f"{'split':>6} {'decided':>8} {'unsat':>6} {'sat':>4} {'seconds':>8}")
    summary = {}
    for split in args.splits:
        mine = [r for r in rows if r["split"] == split]
        dec = [r for r in mine if r["result"] in ("sat", "unsat")]
        s = {"instances": len(mine), "decided": len(dec), "unsat": sum(r["result"] == "unsat" for r in dec),
             "sat": sum(r["result"] == "sat" for r in dec), "seconds": round(sum(r["seconds"] for r in mine), 1)}
        summary[split] = s
        print(f"{split:>6} {s['decided']:>4}/{s['instances']:<3} {s['unsat']:>6} {s['sat']:>4} {s['seconds']:>8}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"commit": commit(), "command": " ".join(["python3", "benchmarks/bench_mnist_fc.py", *(argv or sys.argv[1:])]),
                               "cpu_count": os.cpu_count(), "load_start": load0, "load_end": load1,
                               "summary": summary, "rows": rows}, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
