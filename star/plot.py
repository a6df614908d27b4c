"""`star plot`: learning curves (mean and spread over seeds) and the paper's Figure 3 view (the
partition drawn over the maze, each box coloured by how often the Commander targeted it in the
recorded evaluation episodes)."""
from __future__ import annotations

import io
import json
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.ticker import FuncFormatter  # noqa: E402
import numpy as np  # noqa: E402

import envs  # noqa: E402
from .run import RunDir, RunDirError, atomic_write_bytes  # noqa: E402

__all__ = ["plot_runs", "learning_curves", "figure3", "steps_label"]


# The rows of the learning-curve figure: log.csv column, axis label, whether it is a rate in [0, 1].
CURVES = [("success", "success (eval goal)", True),
          ("ctrl_dist", "Controller distance\nto its subgoals", False),
          ("boxes", "partition size (boxes)", False)]


def steps_label(x: float, pos=None) -> str:
    """A step count as a short tick label: 500, 20k, 1.5M (k = 1e3, M = 1e6; at most three
    significant digits, trailing zeros dropped). Full counts such as 1500000 run into each other
    under a 5-inch-wide axis. `pos` is there for matplotlib's FuncFormatter."""
    x = float(f"{x:.3g}")  # rounded first, so that 999,999 is 1M, not 1e+03k
    for unit, scale in (("M", 1e6), ("k", 1e3)):
        if abs(x) >= scale:
            return f"{x / scale:.3g}{unit}"
    return f"{x:.3g}"


def _save(fig, path: Path) -> Path:
    """The figure as a PNG at `path`, written atomically (a reader never sees half a file)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return path


def _variant_log(run: RunDir, log: list[dict], variant: str) -> list[dict]:
    """`log` with its success read from evaluation variant `variant`'s column (`run.eval_variants`;
    the other curves are training's); RunDirError naming the run's variants where it has none such."""
    key = f"success_{variant}"
    if not log or key not in log[0]:
        have = sorted(k[len("success_"):] for k in (log[0] if log else ()) if k.startswith("success_"))
        raise RunDirError(f"{run.path}: no evaluation variant {variant!r} in log.csv (its variants: "
                          f"{', '.join(have) or 'none'})")
    return [{**r, "success": r[key]} for r in log]


def learning_curves(runs: list[RunDir], out: Path, curves: tuple[str, ...] = tuple(c[0] for c in CURVES),
                    variant: str | None = None) -> Path:
    """Mean and spread (one standard deviation) over seeds, per env and algorithm, one column per
    env, one row per log.csv column of `curves`: by default the success on the evaluation goal,
    the Controller's distance to its subgoals (the low level's progress, visible long before
    success on the ant) and the partition size (refinement); `curves=("success",)` is the
    layout of the paper's Figure 2. With `variant`, the success is that evaluation variant's
    (`run.eval_variants`; every run must have it). Written to out/learning_curves.png."""
    groups = defaultdict(list)
    for r in runs:
        cfg = r.read_config()
        log = r.read_log()
        groups[(cfg.run.env_id, cfg.run.algo)].append(_variant_log(r, log, variant) if variant else log)
    order = list(envs.ENV_IDS)  # the paper's order of the tasks (AntMaze, AntFall, AntMazeCam), then the twins
    envs_ = sorted({e for e, _ in groups}, key=lambda e: (order.index(e) if e in order else len(order), e))
    rows = [c for c in CURVES if c[0] in curves and
            any(c[0] in log[0] for logs in groups.values() for log in logs if log)]
    color = {a: f"C{i}" for i, a in enumerate(sorted({a for _, a in groups}))}  # one colour per algorithm
    fig, axes = plt.subplots(len(rows), len(envs_), figsize=(5 * len(envs_), 2.6 * len(rows) + 0.6),
                             squeeze=False, sharex="col")
    for col, env in enumerate(envs_):
        for row, (key, label, rate) in enumerate(rows):
            ax = axes[row, col]
            for (e, algo), logs in sorted(groups.items()):
                logs = [log for log in logs if log and key in log[0]]
                if e != env or not logs or (key == "boxes" and algo not in ("star", "gara")):
                    continue
                grid = np.unique(np.concatenate([[r["step"] for r in log] for log in logs]))
                ys = np.stack([np.interp(grid, [r["step"] for r in log], [r[key] for r in log]) for log in logs])
                m, sd = ys.mean(0), ys.std(0)
                lo, hi = (np.clip(m - sd, 0, 1), np.clip(m + sd, 0, 1)) if rate else (m - sd, m + sd)
                ax.plot(grid, m, label=f"{algo.upper()} (n={len(logs)})", color=color[algo])
                ax.fill_between(grid, lo, hi, alpha=0.25, color=color[algo])
            ax.set(ylabel=label if not (rate and variant) else f"{label}\nvariant {variant}")
            if rate:
                ax.set(ylim=(-0.02, 1.02), title=env)
            ax.xaxis.set_major_formatter(FuncFormatter(steps_label))
            if row == len(rows) - 1:
                ax.set(xlabel="env steps (k = thousand, M = million)")
            if row == 0:
                ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    return _save(fig, out / "learning_curves.png")


def figure3(run: RunDir, out: Path) -> Path | None:
    p = run / "partition.json"
    if not p.exists():
        return None
    cfg = run.read_config()
    part = json.loads(p.read_text())
    visits = np.load(run / "visits.npy") if (run / "visits.npy").exists() else np.zeros(len(part["boxes"]))
    fig, ax = plt.subplots(figsize=(4.6, 4.2))
    try:
        envs.draw_maze(ax, cfg.run.env_id)
    except Exception:  # drawing is cosmetic; the partition is what matters
        pass
    freq = visits / max(visits.sum(), 1)
    cmap = plt.get_cmap("viridis")
    for b, f in zip(part["boxes"], freq):
        (x0, y0), (x1, y1) = b["lower"][:2], b["upper"][:2]
        ax.add_patch(plt.Rectangle((x0, y0), x1 - x0, y1 - y0, facecolor=cmap(f / max(freq.max(), 1e-9)),
                                   alpha=0.45 if f > 0 else 0.05, edgecolor="k", lw=0.8))
    lo, hi = part["low"], part["high"]
    ax.set(xlim=(lo[0] - 1, hi[0] + 1), ylim=(lo[1] - 1, hi[1] + 1), aspect="equal",
           title=f"{cfg.run.env_id} {cfg.run.algo.upper()}: {len(part['boxes'])} boxes")
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0, freq.max() if freq.max() > 0 else 1))
    fig.colorbar(sm, ax=ax, label="Commander visit frequency")
    fig.tight_layout()
    return _save(fig, out / f"figure3_{run.path.name}.png")


def plot_runs(paths, out=None, variant: str | None = None) -> list[Path]:
    runs = [RunDir(p) for p in paths]
    for r in runs:
        if not (r / "log.csv").exists():
            raise RunDirError(f"{r.path}: no log.csv; is this a run directory with at least one evaluation?")
    out = Path(out) if out else runs[0].path
    out.mkdir(parents=True, exist_ok=True)
    files = [learning_curves(runs, out, variant=variant)]
    for r in runs:
        f = figure3(r, out)
        if f:
            files.append(f)
    return files
