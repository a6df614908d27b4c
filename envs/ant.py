"""The ant tasks (Ant Maze, Ant Fall, Ant Maze Cam) on the official `mujoco` bindings.

The ant is the reference's, not gymnasium's: timestep 0.02 with RK4, 5 substeps per env step,
8 motors with gear 1 and controls in [-30, 30]. The maze is one box geom per wall cell of the
grid in `envs.maze`. Observation (30): qpos[:15] (torso xyz, quaternion wxyz, 8 joint angles),
qvel[:14] and t * 0.001, with t the step count since reset.
"""
from __future__ import annotations

import os

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen rendering without a display; read at import
import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402

from . import maze  # noqa: E402
from .spec import goal_mode_from, check_goal_mode, oracle, sample_goals  # noqa: E402

FRAME_SKIP = 5
CTRL_LIMIT = 30.0
TORSO_Z = 0.75
ANT_NQ, ANT_NV = 15, 14
RESET_QPOS_NOISE = 0.1  # uniform +-0.1 on qpos
RESET_QVEL_NOISE = 0.1  # 0.1 * standard normal on qvel
# Ant Fall's block (mass 0.001, slides y +-8 and z [-4, 0], as the reference). Our additions, so
# that a push reliably sinks it (docs/envs.md): it starts 0.02 above its platform, so that it
# rests on the contact (whose equilibrium is the 0.01 margin) instead of being pressed between
# the contact and its z limit; its y slide has armature 1 (inertia along y like the ant's mass,
# so that the slide limit can stop it; z keeps armature 0 and falls under its own weight) and a
# stiff limit (MuJoCo raises time constants below 2 timesteps to 0.04 anyway).
BLOCK_CLEARANCE = 0.02
BLOCK_Y_ARMATURE = 1.0
BLOCK_Y_SOLREFLIMIT = "0.04 1"
BLOCK_Y_SOLIMPLIMIT = "0.99 0.999 0.001"

# Legs point along the diagonals; each has a hip (about z) and an ankle (about the horizontal axis
# z x leg, so that a positive angle lowers the foot).
_LEGS = ((1, 1), (-1, 1), (-1, -1), (1, -1))


def _leg_xml(k: int, sx: int, sy: int) -> str:
    d = np.array([sx, sy, 0.0]) * 0.2
    axis = np.cross([0.0, 0.0, 1.0], [sx, sy, 0.0])
    f = lambda v: " ".join(f"{c:g}" for c in v)  # noqa: E731
    return f"""
      <body name="leg_{k}" pos="0 0 0">
        <geom name="hip_geom_{k}" type="capsule" fromto="0 0 0 {f(d)}" size="0.08"/>
        <body name="thigh_{k}" pos="{f(d)}">
          <joint name="hip_{k}" type="hinge" axis="0 0 1" range="-30 30"/>
          <geom name="thigh_geom_{k}" type="capsule" fromto="0 0 0 {f(d)}" size="0.08"/>
          <body name="shin_{k}" pos="{f(d)}">
            <joint name="ankle_{k}" type="hinge" axis="{f(axis)}" range="30 70"/>
            <geom name="shin_geom_{k}" type="capsule" fromto="0 0 0 {f(2 * d)}" size="0.08"/>
          </body>
        </body>
      </body>"""


def _box(name: str, xy_box: np.ndarray, z_low: float, z_high: float, extra: str = "") -> str:
    (x0, y0), (x1, y1) = xy_box
    return (
        f'<geom name="{name}" type="box" pos="{(x0 + x1) / 2:g} {(y0 + y1) / 2:g} {(z_low + z_high) / 2:g}" '
        f'size="{(x1 - x0) / 2:g} {(y1 - y0) / 2:g} {(z_high - z_low) / 2:g}" '
        f'contype="1" conaffinity="1" {extra}/>'
    )


def ant_maze_xml(env_id: str) -> str:
    """The MJCF of an ant task: the ant first (so qpos[:15], qvel[:14] are the ant's), then the
    maze. Fall stands on 4-tall platforms with a movable block; Cam has a named "gate" geom."""
    lay = maze.layout(env_id)
    lift = maze.WALL_HEIGHT if lay.elevated else 0.0  # platform top
    solimp = ".995 .995 .01" if lay.elevated else ".8 .8 .01"  # reference: stiffer with a block
    legs = "".join(_leg_xml(k + 1, sx, sy) for k, (sx, sy) in enumerate(_LEGS))
    scene = []
    wall_rgba = 'rgba="0.55 0.55 0.6 1"'
    for k, box in enumerate(lay.cell_boxes(maze.WALL)):  # a wall on Fall stands on its platform
        scene.append(_box(f"wall_{k}", box, 0.0, lift + maze.WALL_HEIGHT, wall_rgba))
    if lay.elevated:
        platform_cells = np.concatenate([lay.cell_boxes(maze.FREE), lay.cell_boxes(maze.BLOCK)])
        for k, box in enumerate(platform_cells):
            scene.append(_box(f"platform_{k}", box, 0.0, lift, 'rgba="0.7 0.7 0.7 1"'))
    for box in lay.cell_boxes(maze.GATE):
        scene.append(_box("gate", box, 0.0, maze.WALL_HEIGHT, 'rgba="0.9 0.75 0.1 1"'))
    block = maze.block_box(env_id)
    contact = ""
    if block is not None:
        (x0, y0), (x1, y1) = block
        centre_z = lift + maze.WALL_HEIGHT / 2 + BLOCK_CLEARANCE
        # Slide joints only (no rotation): along y within one cell, down by one wall height; see
        # docs/envs.md "Fall" for why each setting is what it is.
        scene.append(f"""
    <body name="block" pos="{(x0 + x1) / 2:g} {(y0 + y1) / 2:g} {centre_z:g}">
      <joint name="block_y" type="slide" axis="0 1 0" range="{-maze.BLOCK_SLIDE_Y:g} {maze.BLOCK_SLIDE_Y:g}"
             armature="{BLOCK_Y_ARMATURE:g}" damping="0" solreflimit="{BLOCK_Y_SOLREFLIMIT}"
             solimplimit="{BLOCK_Y_SOLIMPLIMIT}"/>
      <joint name="block_z" type="slide" axis="0 0 1" range="{-maze.BLOCK_SINK_Z:g} 0" armature="0" damping="0"/>
      <geom name="block_geom" type="box" size="{(x1 - x0) / 2:g} {(y1 - y0) / 2:g} {maze.WALL_HEIGHT / 2:g}"
            mass="0.001" contype="2" conaffinity="2" rgba="0.7 0.15 0.15 1"/>
    </body>""")
        # The block touches the ant dynamically (contype/conaffinity bit 2, the ant's geoms have
        # contype 3) and the platforms only through these frictionless pairs: nothing but its
        # own 0.001 weight holds it up, so any friction against a platform would jam it.
        pairs = "".join(  # the platforms and the floor (under the sunk block: it carries the ant)
            f'<pair geom1="block_geom" geom2="{g}" condim="1" margin="0.01" solref=".02 1" '
            f'solimp="{solimp}"/>' for g in [*(f"platform_{k}" for k in range(len(platform_cells))), "floor"])
        contact = f"\n  <contact>{pairs}</contact>"
    low, high = lay.bounds()
    ant_contype = 3 if block is not None else 1  # bit 2: the ant touches Fall's block
    return f"""<mujoco model="{lay.name}">
  <compiler angle="degree" inertiafromgeom="true" autolimits="true"/>
  <option timestep="0.02" integrator="RK4"/>
  <visual><global offwidth="640" offheight="640"/></visual>
  <default>
    <joint armature="1" damping="1" limited="true"/>
    <geom conaffinity="0" contype="{ant_contype}" condim="3" density="5.0" friction="1 0.5 0.5" margin="0.01"
          solref=".02 1" solimp="{solimp}" rgba="0.8 0.6 0.4 1"/>
  </default>
  <worldbody>
    <light pos="{(low[0] + high[0]) / 2:g} {(low[1] + high[1]) / 2:g} 40" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" pos="0 0 0" size="60 60 1" contype="1" conaffinity="1" rgba="0.3 0.35 0.3 1"/>
    <body name="torso" pos="0 0 {TORSO_Z + lift:g}">
      <freejoint name="root"/>
      <geom name="torso_geom" type="sphere" size="0.25"/>{legs}
    </body>
    {chr(10).join("    " + s for s in scene)}
  </worldbody>{contact}
  <actuator>
    {"".join(f'<motor joint="{j}_{k}" ctrlrange="-{CTRL_LIMIT:g} {CTRL_LIMIT:g}" gear="1"/>' for k in range(1, 5) for j in ("hip", "ankle"))}
  </actuator>
</mujoco>"""


class RenderUnavailable(RuntimeError):
    """MuJoCo offscreen rendering could not start (no EGL/OSMesa on this machine)."""


class AntMazeEnv(gym.Env):
    """An ant task of the STAR paper. `env_id` picks the maze: "AntMaze-v0", "AntFall-v0" or
    "AntMazeCam-v0". Reward -||goal - achieved||, success below 5, never terminated (the 500-step
    limit is the TimeLimit that `gymnasium.make` adds)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": int(1 / (0.02 * FRAME_SKIP))}

    def __init__(self, env_id: str = "AntMaze-v0", goal_mode: str = "train",
                 render_mode: str | None = None, width: int = 480, height: int = 480):
        if not env_id.startswith("Ant"):
            raise ValueError(f"AntMazeEnv builds ant tasks; got env_id {env_id!r} (point twins: envs.point)")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode {render_mode!r} is not supported; use None or 'rgb_array'")
        self.env_id = env_id
        self.oracle = oracle(env_id)
        self.goal_mode = check_goal_mode(goal_mode)
        self.render_mode = render_mode
        self._size = (height, width)
        self.model = mujoco.MjModel.from_xml_string(ant_maze_xml(env_id))
        self.data = mujoco.MjData(self.model)
        self._gate = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, "gate")
        self.gate_open = False
        self._renderer = None
        self._t = 0
        self.goal = self.oracle.eval_goal.copy()
        self.action_space = gym.spaces.Box(-CTRL_LIMIT, CTRL_LIMIT, shape=(8,), dtype=np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(ANT_NQ + ANT_NV + 1,), dtype=np.float64)

    # -- gymnasium API ---------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.goal_mode = goal_mode_from(options, self.goal_mode)
        mujoco.mj_resetData(self.model, self.data)
        rng = self.np_random
        self.data.qpos[:ANT_NQ] += rng.uniform(-RESET_QPOS_NOISE, RESET_QPOS_NOISE, size=ANT_NQ)
        self.data.qvel[:ANT_NV] += RESET_QVEL_NOISE * rng.standard_normal(ANT_NV)
        self._set_gate(False)
        mujoco.mj_forward(self.model, self.data)
        self._t = 0
        self.goal = sample_goals(self.oracle, rng, self.goal_mode, 1)[0]
        obs = self._obs()
        return obs, self._info(obs)

    def step(self, action):
        self.data.ctrl[:] = np.clip(action, -CTRL_LIMIT, CTRL_LIMIT)
        mujoco.mj_step(self.model, self.data, nstep=FRAME_SKIP)
        self._t += 1
        if self._gate >= 0 and not self.gate_open and self.cam_condition():
            self._set_gate(True)
        obs = self._obs()
        info = self._info(obs)
        return obs, -info["distance"], False, False, info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self._renderer is None:
            try:
                self._renderer = mujoco.Renderer(self.model, *self._size)
            except Exception as err:  # the GL backends fail with assorted exception types
                raise RenderUnavailable(
                    f"MuJoCo offscreen rendering failed with MUJOCO_GL={os.environ.get('MUJOCO_GL')!r} "
                    f"({type(err).__name__}: {err}). Install EGL (libegl1) or OSMesa (libosmesa6) and set "
                    "MUJOCO_GL=egl or MUJOCO_GL=osmesa before importing envs."
                ) from err
        self._renderer.update_scene(self.data, camera=self._top_camera())
        return self._renderer.render()

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # -- task ------------------------------------------------------------------------------
    def _obs(self) -> np.ndarray:
        d = self.data
        return np.concatenate([d.qpos[:ANT_NQ], d.qvel[:ANT_NV], [self._t * 0.001]])

    def _info(self, obs: np.ndarray) -> dict:
        distance = float(np.linalg.norm(self.goal - self.oracle.achieved(obs)))
        return {"success": distance < self.oracle.success_radius, "distance": distance,
                "goal": self.goal.copy()}

    def heading(self) -> float:
        """The torso's heading: atan2 of its x-axis projected on the xy plane (reference `ori`)."""
        return float(maze.heading_of_quaternion(self.data.qpos[3:7]))

    def cam_condition(self) -> bool:
        return bool(maze.cam_condition(self.data.qpos[:2], self.heading()))

    def _set_gate(self, is_open: bool):
        """Open or close Cam's gate: an open gate keeps its geom but loses its collisions."""
        if self._gate < 0:
            return
        self.gate_open = is_open
        flag = 0 if is_open else 1
        self.model.geom_contype[self._gate] = flag
        self.model.geom_conaffinity[self._gate] = flag
        self.model.geom_rgba[self._gate, 3] = 0.2 if is_open else 1.0

    def warnings(self) -> dict[str, int]:
        """MuJoCo's warning counters that are non-zero (instability, contact overflow, ...)."""
        return {
            mujoco.mjtWarning(k).name: int(self.data.warning[k].number)
            for k in range(len(self.data.warning)) if self.data.warning[k].number
        }

    def set_state(self, qpos: np.ndarray, qvel: np.ndarray):
        """Place the model in a given state (qpos, qvel of the whole model) and recompute."""
        self.data.qpos[:] = qpos
        self.data.qvel[:] = qvel
        mujoco.mj_forward(self.model, self.data)

    def _top_camera(self) -> mujoco.MjvCamera:
        low, high = maze.layout(self.env_id).bounds()
        cam = mujoco.MjvCamera()
        cam.lookat[:] = [(low[0] + high[0]) / 2, (low[1] + high[1]) / 2, 0.0]
        cam.distance = 1.6 * float(max(high - low)) + 8
        cam.elevation = -90.0
        cam.azimuth = 90.0
        return cam
