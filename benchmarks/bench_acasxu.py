"""ACAS Xu through `verify vnnlib`, the way VNN-COMP runs it: one process per instance, with
the instance's timeout, the answer read from the result file.

    python3 benchmarks/bench_acasxu.py                 # the quick subset -> benchmarks/results/acasxu.json
    python3 benchmarks/bench_acasxu.py --full          # all 186 instances of acasxu_instances.csv
    python3 benchmarks/bench_acasxu.py --max-timeout 30 --out results.json

Every answer is checked independently of the verifier: a `sat` counterexample is re-run with
onnxruntime on the original ONNX file (inside the input box, output in the unsafe region); an
`unsat` answer is attacked with random inputs through onnxruntime. A contradicted answer is a
wrong answer and is counted as such. Data: the VNN-COMP 2022 ACAS Xu benchmark (the 45
`ACASXU_run2a_*_batch_2000.onnx` networks, `prop_*.vnnlib` and `acasxu_instances.csv`) in the
folder $ACASXU_DIR names, else in `shared/data/acasxu` under a folder above the repository.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

# one or two instances of every property, including the three results known from the literature
# (1_1 prop 1 holds, 2_1 prop 2 and 1_9 prop 7 are violated)
QUICK = [
    ("1_1", 1), ("2_1", 2), ("1_9", 7), ("1_2", 1), ("3_3", 2), ("1_1", 3), ("2_2", 3), ("1_1", 4),
    ("4_2", 4), ("1_1", 5), ("1_1", 6), ("2_9", 8), ("3_3", 9), ("4_5", 10),
]


def acasxu_dir() -> Path:
    env = os.environ.get("ACASXU_DIR")
    if env:
        return Path(env)
    for p in ROOT.parents:
        if (p / "shared/data/acasxu").is_dir():
            return p / "shared/data/acasxu"
    return ROOT.parent / "shared/data/acasxu"


def instances(data: Path, full: bool) -> list[tuple[str, str, float]]:
    with open(data / "acasxu_instances.csv") as f:
        rows = [(r[0].strip(), r[1].strip(), float(r[2])) for r in csv.reader(f) if r]
    if full:
        return rows
    timeout = {(o, p): t for o, p, t in rows}
    out = []
    for net, prop in QUICK:
        key = (f"ACASXU_run2a_{net}_batch_2000.onnx", f"prop_{prop}.vnnlib")
        out.append((*key, timeout.get(key, 116.0)))
    return out


def independent_check(onnx_path: Path, prop_path: Path, text: str, attack: int, seed: int) -> str:
    """'' when the answer survives; otherwise why it is contradicted."""
    import onnxruntime as ort
    import torch

    from reach.vnnlib import read_vnnlib

    spec = read_vnnlib(prop_path)
    s = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    inp = s.get_inputs()[0]
    shape = [d if isinstance(d, int) and d > 0 else 1 for d in inp.shape]

    def unsafe(y, polys):
        return [k for k, (A, b) in enumerate(polys) if np.all(A.numpy() @ y <= b.numpy())]

    verdict = text.split("\n", 1)[0].strip()
    if verdict == "sat":
        vals = {}
        parts = text.split("\n", 1)[1].replace("(", " ").replace(")", " ").split()
        for name, v in zip(parts[::2], parts[1::2]):
            vals[name] = float(v)
        x = np.array([vals[f"X_{i}"] for i in range(spec.n_inputs)], dtype=np.float32)
        y = s.run(None, {inp.name: x.reshape(shape)})[0].reshape(-1).astype(np.float64)
        for box, polys in spec.cases:
            if bool(box.contains(torch.from_numpy(x.astype(np.float64)))) and unsafe(y, polys):
                return ""
        return "sat counterexample does not re-check with onnxruntime"
    if verdict == "unsat":
        rng = np.random.default_rng(seed)
        for box, polys in spec.cases:
            lo, hi = box.lower.numpy(), box.upper.numpy()
            x = (lo + rng.random((attack, spec.n_inputs)) * (hi - lo)).astype(np.float32)
            x = np.clip(x, lo.astype(np.float32), hi.astype(np.float32))
            ys = np.stack([s.run(None, {inp.name: xi.reshape(shape)})[0].reshape(-1) for xi in x]).astype(np.float64)
            for xi, yi in zip(x, ys):
                if unsafe(yi, polys) and bool(box.contains(torch.from_numpy(xi.astype(np.float64)))):
                    return f"unsat contradicted by the input {xi.tolist()}"
    return ""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--full", action="store_true", help="all instances of acasxu_instances.csv")
    ap.add_argument("--max-timeout", type=float, default=None, help="cap every instance's timeout (seconds)")
    ap.add_argument("--domain", default="deeppoly")
    ap.add_argument("--attack", type=int, default=500, help="random onnxruntime inputs per unsat answer")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "acasxu.json"),
                    help="per-instance results (JSON; default benchmarks/results/acasxu.json)")
    ap.add_argument("--threads", type=int, default=None,
                    help="OMP_NUM_THREADS for each verify process (default: torch's own choice)")
    ap.add_argument("--only", help="comma-separated net_prop pairs, e.g. 1_1:1,2_1:2")
    args = ap.parse_args()
    data = acasxu_dir()
    rows = instances(data, args.full)
    if args.only:
        want = {(f"ACASXU_run2a_{a.split(':')[0]}_batch_2000.onnx", f"prop_{a.split(':')[1]}.vnnlib") for a in args.only.split(",")}
        rows = [r for r in rows if (r[0], r[1]) in want]
    env = dict(os.environ)
    if args.threads:
        env["OMP_NUM_THREADS"] = str(args.threads)
    results = []
    t_all = time.perf_counter()
    for onnx_file, prop_file, timeout in rows:
        t = min(timeout, args.max_timeout) if args.max_timeout else timeout
        with tempfile.TemporaryDirectory() as tmp:
            res = Path(tmp) / "result.txt"
            t0 = time.perf_counter()
            try:
                p = subprocess.run([sys.executable, "-m", "verify", "vnnlib", str(data / onnx_file), str(data / prop_file),
                                    "--timeout", str(t), "--result", str(res), "--domain", args.domain, "--verbose"],
                                   cwd=ROOT, capture_output=True, text=True, timeout=t + 60, env=env)
                text = res.read_text() if res.exists() else "error\n"
                stderr = p.stderr
            except subprocess.TimeoutExpired:
                text, stderr = "timeout\n", "killed: did not stop within timeout + 60 s"
            wall = time.perf_counter() - t0
        verdict = text.split("\n", 1)[0].strip()
        try:
            wrong = independent_check(data / onnx_file, data / prop_file, text, args.attack, 0) if verdict in ("sat", "unsat") else ""
        except Exception as e:  # the check itself failing must not lose the run; it is reported as unchecked
            wrong = f"independent check failed: {type(e).__name__}: {e}"
        info = {}
        for line in stderr.splitlines():
            if line.startswith("; {"):
                info = json.loads(line[2:])
        r = {"onnx": onnx_file, "property": prop_file, "timeout": t, "result": verdict, "seconds": round(wall, 2),
             "wrong": wrong, "info": info, "stderr_tail": stderr.strip().splitlines()[-1:] if verdict == "error" else []}
        results.append(r)
        net = onnx_file.removeprefix("ACASXU_run2a_").removesuffix("_batch_2000.onnx")
        print(f"{net:>4} {prop_file:<15} {verdict:<8} {wall:7.2f} s  (limit {t:g} s){'  WRONG: ' + wrong if wrong else ''}",
              flush=True)
    total = time.perf_counter() - t_all
    solved = [r for r in results if r["result"] in ("sat", "unsat")]
    wrong = [r for r in results if r["wrong"]]
    by = {}
    for r in results:
        by[r["result"]] = by.get(r["result"], 0) + 1
    print(f"\n{len(solved)}/{len(results)} decided ({', '.join(f'{k} {v}' for k, v in sorted(by.items()))}); "
          f"{len(wrong)} wrong; total {total:.1f} s, in solved instances {sum(r['seconds'] for r in solved):.1f} s")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps({"domain": args.domain, "results": results, "total_s": total}, indent=2))
    return 1 if wrong else 0


if __name__ == "__main__":
    sys.exit(main())
