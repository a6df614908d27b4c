"""What the point does on PointFall-v0: the block, the pit, the crossing.

    python3 benchmarks/star_fall_diagnosis.py train --seed 1 --steps 80000 --out runs/falldiag-s1 [--set KEY=VALUE ...]
    python3 benchmarks/star_fall_diagnosis.py eval RUN [--episodes 2]

`train` trains a STAR run (as `star train` does) and counts, per 5,000 steps of training
episodes, those in which the point pushed the block (moved it by more than 0.5), sank it into the
pit, ended in the pit, or got past the pit on the platform (y > 20). `eval` loads a run and
prints, every Commander decision of its evaluation episodes, the target box, psi, the block's y
and whether the point has fallen or the block sunk. Both read the twin's own state
(`envs.point.PointCore`); the counting wraps its `reset` and `step_one` and changes nothing they
compute. Writes benchmarks/results/fall_diagnosis_{train,eval}{tag}.json.
"""
from __future__ import annotations

import argparse
import collections
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import envs.point as point  # noqa: E402
from star.config import Config, parse_assignments  # noqa: E402

ENV = "PointFall-v0"


def _count_training(every: int = 5000):
    """Wrap PointCore so that each training episode's block/pit outcome is counted per `every`
    env steps (of training envs only: the evaluation env is built with goal_mode "eval")."""
    stats = collections.defaultdict(collections.Counter)
    clock = {"t": 0}
    reset, step_one = point.PointCore.reset, point.PointCore.step_one

    def counted_step(self, action):
        out = step_one(self, action)
        if getattr(self, "_counted", False):
            clock["t"] += 1
            self._max_block = max(self._max_block, float(self.block_y[0]))
            if not self.fallen[0]:
                self._max_y = max(self._max_y, float(self.y[0]))
        return out

    def counted_reset(self, rng, idx, goal_mode):
        if getattr(self, "_counted", False):  # an episode ending at step t (>= 1) counts in t - 1's bucket
            c = stats[max(clock["t"] - 1, 0) // every * every]
            c["episodes"] += 1
            c["pushed"] += self._max_block > self.block_y0 + 0.5
            c["sunk"] += bool(self.dropped[0])
            c["fallen"] += bool(self.fallen[0])
            c["crossed"] += self._max_y > 20
        self._counted, self._max_block, self._max_y = goal_mode == "train", -np.inf, -np.inf
        return reset(self, rng, idx, goal_mode)

    point.PointCore.reset, point.PointCore.step_one = counted_reset, counted_step
    return stats


def train(a) -> dict:
    from star.train import Trainer
    stats = _count_training()
    cfg = Config.for_env(ENV, "star").override({"run.steps": a.steps, "run.seed": a.seed, **parse_assignments(a.set)})
    tr = Trainer(cfg, a.out, progress=True).learn()
    success = {int(r["step"]): r["success"] for r in tr.rows}
    rows = [{"steps_from": k, **dict(stats[k]), "eval_success_at_end": success.get(k + 5000)} for k in sorted(stats)]
    print("| steps | training episodes | block pushed | block sunk | ended in the pit | crossed (y > 20) | eval success at the end |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['steps_from'] // 1000}k-{(r['steps_from'] + 5000) // 1000}k | {r.get('episodes', 0)} | {r.get('pushed', 0)} | "
              f"{r.get('sunk', 0)} | {r.get('fallen', 0)} | {r.get('crossed', 0)} | {r['eval_success_at_end']} |")
    return {"run": str(a.out), "seed": a.seed, "steps": a.steps, "set": a.set, "per_5000_steps": rows}


def evaluate(a) -> dict:
    import gymnasium as gym
    import envs  # noqa: F401
    from star.algos import make_agent
    from star.run import RunDir
    from star.train import load_agent, read_checkpoint
    run = RunDir(a.run)
    cfg = run.read_config()
    if cfg.run.env_id != ENV:
        raise SystemExit(f"star_fall_diagnosis.py: {a.run} is a {cfg.run.env_id} run, not {ENV}")
    state = read_checkpoint(run, cfg)
    env = gym.make(ENV, goal_mode="eval")
    agent = make_agent(cfg.run.algo, cfg, env)
    load_agent(run, agent, state)
    core = env.unwrapped.core
    episodes = []
    for e in range(a.episodes):
        obs, info = env.reset(seed=20_000 + cfg.run.seed + e, options={"goal_mode": "eval"})
        agent.reset(obs, info)
        done, t, decisions = False, 0, []
        while not done:
            act = agent.act(obs, explore=False)
            if t % agent.k == 0:
                decisions.append({"t": t, "target": int(agent.goal_sequence[-1]), "psi": np.round(obs[:3], 2).tolist(),
                                  "block_y": round(float(core.block_y[0]), 2), "fallen": bool(core.fallen[0]),
                                  "sunk": bool(core.dropped[0])})
            nxt, r, term, trunc, info = env.step(act)
            agent.observe(obs, act, r, nxt, info, learn=False)
            obs, done, t = nxt, term or trunc, t + 1
        episodes.append({"success": bool(info["success"]), "final_psi": np.round(obs[:3], 2).tolist(),
                         "decisions": decisions})
        print(f"episode {e}: success {info['success']}, final psi {np.round(obs[:3], 2).tolist()}")
        for d in decisions:
            print(f"  t {d['t']:3d}  target G_{d['target']:<3d} psi {d['psi']}  block y {d['block_y']:5.2f}  "
                  f"fallen {d['fallen']}  sunk {d['sunk']}")
    p = agent.partition
    return {"run": str(run.path), "step": state["step"], "boxes": [[lo.tolist(), hi.tolist()] for lo, hi in zip(p.lowers, p.uppers)],
            "episodes": episodes}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--steps", type=int, default=80_000)
    t.add_argument("--out", required=True)
    t.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    e = sub.add_parser("eval")
    e.add_argument("run")
    e.add_argument("--episodes", type=int, default=2)
    for p in (t, e):
        p.add_argument("--tag", default="")
    a = ap.parse_args(argv)
    out = train(a) if a.cmd == "train" else evaluate(a)
    path = ROOT / "benchmarks" / "results" / f"fall_diagnosis_{a.cmd}{a.tag}.json"
    path.write_text(json.dumps(out, indent=1))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
