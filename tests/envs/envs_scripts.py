"""Scripted controllers shared by the env tests: waypoint followers for the point twins."""
from __future__ import annotations

import numpy as np

# Waypoints (x, y) that solve each point twin from the start; Cam turns to heading -0.5 at the
# camera spot first, Fall pushes the block up column x = 8 into the pit and crosses on it.
WAYPOINTS = {
    "PointMaze-v0": [(16, 0), (16, 16), (0, 16)],
    "PointMazeCam-v0": [(18, 2), "turn", (16, 2), (16, 16), (0, 16)],
    "PointFall-v0": [(8, 0), (8, 25), (0, 26)],
}


def run_waypoints(env, waypoints, max_steps=500):
    """Drive a point twin through `waypoints`; returns the list of (obs, reward, info) per step."""
    obs, info = env.reset(seed=0, options={"goal_mode": "eval"})
    core = env.unwrapped.core
    trace, k = [], 0
    for _ in range(max_steps):
        act = np.zeros(env.action_space.shape)
        wp = waypoints[min(k, len(waypoints) - 1)]
        if wp == "turn":
            act[2] = np.clip((-0.5 - core.heading[0]) / 0.5, -1, 1)
            k += abs(core.heading[0] + 0.5) < 0.05
        else:
            err = np.array(wp, float) - np.array([core.x[0], core.y[0]])
            act[:2] = np.clip(err - np.array([core.vx[0], core.vy[0]]), -1, 1)
            k += np.linalg.norm(err) < 0.5
        obs, reward, term, trunc, info = env.step(act.astype(np.float32))
        trace.append((obs, reward, info))
        if info["success"]:
            break
    return trace
