"""A VNN-COMP benchmark through `verify batch`, every answer checked independently of the verifier.

    python3 benchmarks/bench_vnncomp.py rl_benchmarks --sample 20     # 20 of 296, drawn with --seed
    python3 benchmarks/bench_vnncomp.py acasxu --limit 10 --timeout-scale 0.5
    python3 benchmarks/bench_vnncomp.py mnist_fc --sample 6 --split relu

The instances run in this one process through `verify.batch.run_batch` (what `verify batch`
runs: each instance under its listed timeout times --timeout-scale, hard). Then each answer is
checked without the verifier's code for it:
- `sat`: the counterexample is run again with onnxruntime on the original ONNX file, in a session
  of its own: it must lie in one of the property's input boxes and its output in that box's unsafe
  set, exactly (no tolerance).
- `unsat`: attacked per input box by `--attack` uniform random inputs and projected sign-gradient
  descent on the unsafe set's margin from the 8 best of them (gradients from the network as
  `reach` imported it, in float32); the 64 best points of all are judged by onnxruntime on the
  original file. A point the property calls unsafe contradicts the answer.
A contradicted answer is a wrong answer, counted and printed as such (exit status 1).

It prints one line per instance, then the report: decided, sat, unsat, timeouts, unknown, errors,
wrong, total and median seconds, the time spent loading against searching, and the undecided
instances by model; the rows, the load average (other jobs share the cores) and the commit go to
JSON (default benchmarks/results/vnncomp_BENCHMARK.json).

Data: acasxu from $ACASXU_DIR (acasxu_instances.csv); rl_benchmarks and mnist_fc from
$VNNCOMP2022_DIR/NAME (instances.csv, files gzipped as published); without the variables, from
shared/data/acasxu and shared/data/vnncomp2022 in a folder above the repository.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from reach.files import atomic_write_text, read_maybe_gzipped  # noqa: E402
from reach.onnx import load_onnx  # noqa: E402
from reach.vnnlib import read_vnnlib  # noqa: E402
from verify.batch import Progress, read_instances, resolve, run_batch, summary  # noqa: E402
from verify.decide import Options, torch_threads  # noqa: E402

BENCHMARKS = {"acasxu": ("ACASXU_DIR", "shared/data/acasxu", "acasxu_instances.csv"),
              "rl_benchmarks": ("VNNCOMP2022_DIR", "shared/data/vnncomp2022", "instances.csv"),
              "mnist_fc": ("VNNCOMP2022_DIR", "shared/data/vnncomp2022", "instances.csv")}


def data_dir(benchmark: str) -> Path:
    var, default, _ = BENCHMARKS[benchmark]
    sub = "" if benchmark == "acasxu" else benchmark
    if os.environ.get(var):
        return Path(os.environ[var]) / sub
    for up in ROOT.parents:
        if (up / default).is_dir():
            return up / default / sub
    return ROOT.parent / default / sub


def commit() -> str:
    r = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True)
    # edits of the code count, results written by benchmarks (this one's earlier runs included) do not
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", ".", ":!benchmarks/results"],
                           cwd=ROOT, capture_output=True, text=True).stdout.strip()
    return r.stdout.strip() + ("+changes" if dirty else "")


def mnist_instances_problem(data: Path, instances) -> str | None:
    """None when every one of `instances` (MODEL/PROPERTY, e.g. 256x4/prop_0_0.05) is in
    mnist_fc's folder `data`, else the error to print, naming those that are not: for the
    scripts that take mnist_fc instances by name."""
    missing = [i for i in instances if i.count("/") != 1
               or not (data / "onnx" / f"mnist-net_{i.split('/')[0]}.onnx.gz").is_file()
               or not (data / "vnnlib" / f"{i.split('/')[1]}.vnnlib.gz").is_file()]
    if not missing:
        return None
    return f"no such mnist_fc instance (MODEL/PROPERTY, e.g. 256x4/prop_0_0.05) in {data}: {', '.join(missing)}"


def start_mnist(instances, threads: int):
    """For a script that takes mnist_fc instances by name: torch's threads set, then (the
    mnist_fc folder, the commit, the load averages now); None, the problem printed to stderr,
    when the folder or one of `instances` is not there."""
    data = data_dir("mnist_fc")
    problem = (f"mnist_fc: no {data / 'onnx'} (set VNNCOMP2022_DIR), so no instance {', '.join(instances)}"
               if not (data / "onnx").is_dir() else mnist_instances_problem(data, instances))
    if problem:
        print(problem, file=sys.stderr)
        return None
    torch.set_num_threads(threads)
    return data, commit(), os.getloadavg()


def write_results(out: Path, script: str, argv, load0, threads: int, fields: dict) -> None:
    """Print the load averages since `load0`, then write `fields` as JSON to `out` (atomically),
    after the command that made them and before `load_start` / `load_end`."""
    load1 = os.getloadavg()
    print(f"load average (1, 5, 15 min): start {tuple(round(x, 2) for x in load0)}, end "
          f"{tuple(round(x, 2) for x in load1)}; {os.cpu_count()} CPUs; torch threads {threads}")
    command = " ".join(["python3", f"benchmarks/{script}", *(argv if argv is not None else sys.argv[1:])])
    atomic_write_text(out, json.dumps({"command": command, **fields, "load_start": load0, "load_end": load1},
                                      indent=1) + "\n")
    print(f"wrote {out}")


# ---------------------------------------------------------------------------------------- checks
class Judge:
    """onnxruntime on the original ONNX file, in a session of its own (default options), and the
    property read again from its file."""

    def __init__(self, model: Path, prop: Path):
        import onnxruntime as ort

        self.session = ort.InferenceSession(read_maybe_gzipped(model), providers=["CPUExecutionProvider"])
        inp = self.session.get_inputs()[0]
        self.name = inp.name
        self.shape = [d if isinstance(d, int) and d > 0 else 1 for d in inp.shape]
        self.spec = read_vnnlib(prop)

    def output(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(self.session.run(None, {self.name: x.astype(np.float32).reshape(self.shape)})[0],
                          dtype=np.float64).reshape(-1)

    @staticmethod
    def unsafe(y: np.ndarray, polys) -> bool:
        return any(bool(np.all(A.numpy() @ y <= b.numpy())) for A, b in polys)

    def counterexample_holds(self, x: np.ndarray) -> bool:
        y = self.output(x)
        x64 = x.astype(np.float32).astype(np.float64)
        return any(bool(np.all(x64 >= box.lower.numpy()) and np.all(x64 <= box.upper.numpy())) and
                   self.unsafe(y, polys) for box, polys in self.spec.cases)


def _margin(y: torch.Tensor, polys) -> torch.Tensor:
    """(N, n_out) -> (N,): <= 0 exactly where y is in some unsafe polytope A y <= b."""
    per = [(y @ A.T.to(y.dtype) - b.to(y.dtype)).max(dim=-1).values for A, b in polys]
    return torch.stack(per, dim=-1).min(dim=-1).values


def attack(judge: Judge, net32, samples: int, seed: int, steps: int = 20, starts: int = 8, judged: int = 64):
    """An input the property calls unsafe, found by random and gradient-searched inputs and
    confirmed by onnxruntime, or None."""
    g = torch.Generator().manual_seed(seed)
    for box, polys in judge.spec.cases:
        lo, hi = box.lower.float(), box.upper.float()
        x = lo + torch.rand(samples, box.dim, generator=g) * (hi - lo)
        with torch.no_grad():
            m = _margin(net32(x), polys)
        best = x[m.argsort()[:starts]].clone()
        for step in range(steps):  # projected sign-gradient descent on the margin
            best.requires_grad_(True)
            (grad,) = torch.autograd.grad(_margin(net32(best), polys).sum(), best)
            alpha = 0.25 * (1 - step / steps) + 0.01
            best = torch.minimum(torch.maximum(best.detach() - alpha * (hi - lo) * grad.sign(), lo), hi)
        cand = torch.cat([x, best])
        with torch.no_grad():
            order = _margin(net32(cand), polys).argsort()[:judged]
        for xi in cand[order].numpy():
            if judge.unsafe(judge.output(xi), polys):
                return xi
    return None


def check_row(row, root: Path, samples: int, seed: int) -> str:
    """'' when the answer survives; otherwise why it is contradicted ('unchecked: ...' if the
    check itself could not run)."""
    if row.verdict not in ("sat", "unsat"):
        return ""
    try:
        model, prop = resolve(root, row.instance.model), resolve(root, row.instance.prop)
        judge = Judge(model, prop)
        if row.verdict == "sat":
            ok = judge.counterexample_holds(row.decision.x)
            return "" if ok else "sat counterexample does not re-check with onnxruntime"
        x = attack(judge, load_onnx(model).to_torch(torch.float32), samples, seed)
        return "" if x is None else f"unsat contradicted by the input {x.tolist()}"
    except Exception as e:  # the check failing must not lose the run: reported as unchecked
        return f"unchecked: {type(e).__name__}: {e}"


# ---------------------------------------------------------------------------------------- report
def report(rows: list[dict], wall: float) -> tuple[str, dict]:
    s = summary([[r["model"], r["property"], r["verdict"], str(r["seconds"])] for r in rows])
    s["wrong"] = sum(1 for r in rows if r["check"] and not r["check"].startswith("unchecked"))
    s["unchecked"] = sum(1 for r in rows if r["check"].startswith("unchecked"))
    s["load_s"] = round(sum(r["info"].get("load_s", 0.0) for r in rows), 2)
    s["search_s"] = round(s["total_s"] - s["load_s"], 2)
    s["wall_s"] = round(wall, 1)
    decided = [r["seconds"] for r in rows if r["verdict"] in ("sat", "unsat")]
    s["median_decided_s"] = round(statistics.median(decided), 3) if decided else None
    undecided: dict[str, list[str]] = {}
    for r in rows:
        if r["verdict"] not in ("sat", "unsat"):
            undecided.setdefault(Path(r["model"]).name, []).append(f"{Path(r['property']).name} ({r['verdict']})")
    s["undecided_by_model"] = undecided
    keys = ["instances", "decided", "sat", "unsat", "timeout", "unknown", "error", "wrong", "total_s", "median_s"]
    head = ["instances", "decided", "sat", "unsat", "timeout", "unknown", "error", "wrong", "total s", "median s"]
    vals = [str(s[k]) if not k.endswith("_s") else f"{s[k]:.2f}" for k in keys]
    w = [max(len(a), len(b)) for a, b in zip(head, vals)]
    lines = ["  ".join(c.rjust(n) for c, n in zip(line, w)) for line in (head, vals)]
    lines.append(f"time: {s['load_s']:.1f} s loading models and parsing properties, {s['search_s']:.1f} s searching; "
                 f"median of the decided {s['median_decided_s']} s; {s['wall_s']} s wall including the checks")
    for model, props in undecided.items():
        lines.append(f"undecided on {model}: {len(props)}: {', '.join(props[:8])}{' ...' if len(props) > 8 else ''}")
    return "\n".join(lines), s


def results_json(meta: dict, rows: list[dict]) -> str:
    """The JSON file: the run's metadata indented, then one line per instance."""
    head = json.dumps(meta, indent=1)[:-2]  # without the closing "\n}"
    return head + ',\n "rows": [\n  ' + ",\n  ".join(json.dumps(r) for r in rows) + "\n ]\n}\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("benchmark", choices=sorted(BENCHMARKS))
    pick = ap.add_mutually_exclusive_group()
    pick.add_argument("--limit", type=int, help="the first N instances of the instances file")
    pick.add_argument("--sample", type=int, help="N instances drawn at random (--seed), run in file order")
    ap.add_argument("--match", metavar="REGEX", help="only the instances whose 'MODEL PROPERTY' (as the instances "
                    "file names them) matches, e.g. '256x4'; before --limit or --sample")
    ap.add_argument("--seed", type=int, default=0, help="for --sample and the attacks (default 0)")
    ap.add_argument("--timeout-scale", type=float, default=1.0, help="each instance's limit: listed timeout x F")
    ap.add_argument("--domain", default="deeppoly-native", help="verify's --domain (default deeppoly-native, verify's)")
    ap.add_argument("--split", default="auto", help="verify's --split (default auto)")
    ap.add_argument("--refine-hidden", type=int, default=Options.refine_hidden, metavar="M",
                    help=f"verify's --refine-hidden (default {Options.refine_hidden}, verify's)")
    ap.add_argument("--refine-after", type=float, default=Options.refine_after, metavar="S",
                    help=f"decide.Options.refine_after (default {Options.refine_after:g}, verify's)")
    ap.add_argument("--refine-leaves", type=int, default=Options.refine_leaves, metavar="N",
                    help=f"verify's --refine-leaves (default {Options.refine_leaves}, verify's; 0: 1 s per bound)")
    ap.add_argument("--frontier-mb", type=int, default=Options.frontier_mb, metavar="MB",
                    help=f"verify's --frontier-mb (default {Options.frontier_mb}, verify's)")
    ap.add_argument("--workers", type=int, default=Options.workers, metavar="N",
                    help=f"verify's --workers (default {Options.workers}, verify's)")
    ap.add_argument("--attack", type=int, default=1000, help="random inputs per input box against each unsat")
    ap.add_argument("--threads", type=int, default=1, help="torch threads, as verify's --threads (default 1)")
    ap.add_argument("--out", help="JSON (default benchmarks/results/vnncomp_BENCHMARK.json)")
    args = ap.parse_args(argv)
    data = data_dir(args.benchmark)
    csv_path = data / BENCHMARKS[args.benchmark][2]
    if not csv_path.is_file():
        var = BENCHMARKS[args.benchmark][0]
        print(f"{args.benchmark}: no {csv_path} (set {var})", file=sys.stderr)
        return 2
    instances = read_instances(csv_path)
    if args.match:
        try:
            pattern = re.compile(args.match)
        except re.error as e:
            print(f"--match: not a regular expression: {args.match!r} ({e})", file=sys.stderr)
            return 2
        instances = [inst for inst in instances if pattern.search(f"{inst.model} {inst.prop}")]
        if not instances:
            print(f"--match: no instance of {csv_path} matches {args.match!r}", file=sys.stderr)
            return 2
    if args.limit:
        instances = instances[: args.limit]
    elif args.sample and args.sample < len(instances):
        keep = set(random.Random(args.seed).sample(range(len(instances)), args.sample))
        instances = [inst for k, inst in enumerate(instances) if k in keep]
    try:
        options = Options(domain=args.domain, split=args.split, refine_hidden=args.refine_hidden,
                          refine_after=args.refine_after, refine_leaves=args.refine_leaves,
                          frontier_mb=args.frontier_mb, workers=args.workers)
    except ValueError as e:
        print(f"bench_vnncomp: {e}", file=sys.stderr)
        return 2
    code_version = commit()  # read before the run: what ran, whatever is edited meanwhile
    load0, t_all, rows = os.getloadavg(), time.perf_counter(), []

    def on_row(row):
        check = check_row(row, data, args.attack, args.seed)
        info = row.decision.info if row.decision else {}
        rows.append({"model": row.instance.model, "property": row.instance.prop, "verdict": row.verdict,
                     "seconds": round(row.seconds, 3), "timeout": row.timeout, "note": row.note, "check": check,
                     "info": {k: v for k, v in info.items() if isinstance(v, (int, float, str, list))},
                     "load1": round(os.getloadavg()[0], 2)})
        flag = f"  WRONG: {check}" if check and not check.startswith("unchecked") else (f"  {check}" if check else "")
        print(f"{Path(row.instance.model).stem:>28} {Path(row.instance.prop).name:<40} {row.verdict:<8} "
              f"{row.seconds:7.2f} s (limit {row.timeout:g} s){flag}", flush=True)

    with torch_threads(args.threads):
        run_batch(instances, data, options, args.timeout_scale, on_row=on_row, progress=Progress(len(instances)))
    wall = time.perf_counter() - t_all
    load1 = os.getloadavg()
    text, s = report(rows, wall)
    print()
    print(text)
    print(f"load average (1, 5, 15 min): start {tuple(round(x, 2) for x in load0)}, end "
          f"{tuple(round(x, 2) for x in load1)}; {os.cpu_count()} CPUs; torch threads {args.threads}")
    out = Path(args.out or ROOT / "benchmarks" / "results" / f"vnncomp_{args.benchmark}.json")
    command = " ".join(["python3", "benchmarks/bench_vnncomp.py", *(argv if argv is not None else sys.argv[1:])])
    atomic_write_text(out, results_json({"benchmark": args.benchmark, "command": command, "commit": code_version,
                                         "options": vars(args), "cpu_count": os.cpu_count(),
                                         "torch_threads": args.threads, "load_start": load0,
                                         "load_end": load1, "summary": s}, rows))
    print(f"wrote {out}")
    return 1 if s["wrong"] else 0


if __name__ == "__main__":
    sys.exit(main())
