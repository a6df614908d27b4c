"""envs: the STAR paper's ant mazes on `mujoco` + `gymnasium`, and their numpy point twins.

`import envs` registers AntMaze-v0, AntFall-v0, AntMazeCam-v0 and PointMaze-v0, PointFall-v0,
PointMazeCam-v0 with gymnasium; see docs/envs.md.
"""
from __future__ import annotations

import gymnasium

from .maze import draw_maze, layout, wall_boxes
from .spec import MAX_EPISODE_STEPS, ORACLES, OracleSpec, oracle

ANT_IDS = ("AntMaze-v0", "AntFall-v0", "AntMazeCam-v0")
POINT_IDS = ("PointMaze-v0", "PointFall-v0", "PointMazeCam-v0")
ENV_IDS = ANT_IDS + POINT_IDS


def _point_vec_entry(num_envs: int, env_id: str, **kwargs):
    from .point import PointVecEnv

    return PointVecEnv(env_id=env_id, num_envs=num_envs, **kwargs)


def make_point_vec(env_id: str, num_envs: int, seed: int | None = None, **kwargs):
    """A `PointVecEnv` of `num_envs` point twins (numpy, batched, NEXT_STEP autoreset at 500)."""
    if env_id not in POINT_IDS:
        raise ValueError(f"make_point_vec takes a point twin id {POINT_IDS}; got {env_id!r}")
    from .point import PointVecEnv

    return PointVecEnv(env_id=env_id, num_envs=num_envs, seed=seed, **kwargs)


def _register():
    registered = gymnasium.registry
    for env_id in ANT_IDS:
        if env_id not in registered:
            gymnasium.register(env_id, entry_point="envs.ant:AntMazeEnv",
                               max_episode_steps=MAX_EPISODE_STEPS, kwargs={"env_id": env_id})
    # The point twins skip gymnasium's PassiveEnvChecker wrapper (a measurable share of a ~10 us
    # step); tests/envs runs the full `check_env` on them instead.
    for env_id in POINT_IDS:
        if env_id not in registered:
            gymnasium.register(env_id, entry_point="envs.point:PointMazeEnv",
                               vector_entry_point="envs:_point_vec_entry", disable_env_checker=True,
                               max_episode_steps=MAX_EPISODE_STEPS, kwargs={"env_id": env_id})


_register()

__all__ = ["ANT_IDS", "POINT_IDS", "ENV_IDS", "OracleSpec", "ORACLES", "oracle", "make_point_vec",
           "draw_maze", "layout", "wall_boxes"]
