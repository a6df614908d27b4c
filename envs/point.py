"""Point-mass twins of the ant tasks, in pure numpy and batched over environments.

The point lives in the ant's maze (same grid, coordinates, goals, reward and success) and moves
as a damped double integrator: v <- 0.5 v + 0.5 a, p <- p + v, with a in [-1, 1]^2, so its speed
tops out at 1 unit per step (the U-shaped path of Ant Maze takes about 50 steps). Walls are
resolved per axis against the collision grid (exact for a square footprint of half-side 0.5
moving less than one cell per step). Cam adds a heading turned by a third action; Fall a block
pushable along y that sinks into the pit and becomes a bridge, and a pit that the point falls
into when its footprint is wholly over it. One `PointCore` steps N points at once; the gymnasium
`PointMazeEnv` is a core of one and `PointVecEnv` a core of N.
"""
from __future__ import annotations

import math

import numpy as np
import gymnasium as gym
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from . import maze
from .spec import check_goal_mode, goal_mode_from, oracle, sample_goals

DAMPING = 0.5  # v <- DAMPING v + ACCEL a: terminal speed ACCEL / (1 - DAMPING) = 1 per step
ACCEL = 0.5
TURN_RATE = 0.5  # Cam: heading += TURN_RATE * a[2] (radians per step)
HALF = 0.5  # half-side of the point's square footprint
EPS = 1e-6  # gap left at a face after a contact, so the footprint never touches a solid cell
Z_ABOVE = 0.5  # the point's height above the surface it stands on (Fall's z)
RESET_NOISE = 0.1
PI, TWO_PI = math.pi, 2 * math.pi


class PointCore:
    """The batched dynamics of one point task: state arrays of shape (N,), no loop over envs."""

    def __init__(self, env_id: str, num_envs: int):
        if not env_id.startswith("Point"):
            raise ValueError(f"PointCore builds point twins; got env_id {env_id!r}")
        self.env_id, self.n = env_id, int(num_envs)
        self.oracle = oracle(env_id)
        self.lay = maze.layout(env_id)
        self.has_pit = self.lay.elevated
        self.has_gate = bool((self.lay.codes == maze.GATE).any())
        codes = self.lay.codes
        # solid[level, row, col]: 0 on the ground or platform, 1 the same with the gate open,
        # 2 fallen into the pit (everything but the pit is a wall from below).
        self.solid = np.stack([
            (codes == maze.WALL) | (codes == maze.GATE),
            codes == maze.WALL,
            codes != maze.PIT,
        ])
        self.over_pit = codes == maze.PIT
        self._grid_max = (codes.shape[1] - 1, codes.shape[0] - 1)  # largest column, row
        # Precomputed tables of the scalar path (`step_one`): the same grids as nested lists.
        self._origin = tuple(self.lay.origin.tolist())
        self._solid_lists = self.solid.tolist()
        self._over_pit_lists = self.over_pit.tolist()
        self._cam_x = (maze.CAM_REGION_LOW[0], maze.CAM_REGION_HIGH[0])
        self._cam_y_high = maze.CAM_REGION_HIGH[1]
        self._cam_h = maze.CAM_HEADING_RANGE
        if self.has_pit:
            self.pit = maze.pit_box(env_id)
            block = maze.block_box(env_id)
            self.block_x = block[:, 0]  # (2,) the block slides along y only
            self.block_half = float(block[1, 1] - block[0, 1]) / 2
            self.block_y0 = float(block.mean(axis=0)[1])
            # It sinks once its footprint clears the platform edge at the pit's lower side.
            self.block_drop_y = float(self.pit[0, 1]) + self.block_half
            self._block_x_floats = tuple(self.block_x.tolist())
            self._block_y_lo = self.block_y0 - maze.BLOCK_SLIDE_Y
            self._block_y_hi = self.block_y0 + maze.BLOCK_SLIDE_Y
        self.obs_dim = {"maze": 5, "fall": 8, "cam": 7}[self.lay.name]
        self.act_dim = 3 if self.has_gate else 2
        z = np.zeros(self.n)
        self.x, self.y, self.vx, self.vy, self.t = z.copy(), z.copy(), z.copy(), z.copy(), z.copy()
        self.heading, self.gate_open = z.copy(), np.zeros(self.n, bool)
        self.fallen, self.block_y, self.dropped = np.zeros(self.n, bool), z.copy(), np.zeros(self.n, bool)
        self.goal = np.tile(self.oracle.eval_goal, (self.n, 1))

    # -- state ------------------------------------------------------------------------------
    def reset(self, rng: np.random.Generator, mask: np.ndarray | None, goal_mode: str):
        """Reset the envs where `mask` is True (all when None)."""
        idx = np.arange(self.n) if mask is None else np.flatnonzero(mask)
        k = len(idx)
        self.x[idx], self.y[idx] = rng.uniform(-RESET_NOISE, RESET_NOISE, (2, k))
        self.vx[idx], self.vy[idx] = RESET_NOISE * rng.standard_normal((2, k))
        self.heading[idx] = rng.uniform(-RESET_NOISE, RESET_NOISE, k)
        self.t[idx] = 0
        self.gate_open[idx] = self.fallen[idx] = self.dropped[idx] = False
        if self.has_pit:
            self.block_y[idx] = self.block_y0
        self.goal[idx] = sample_goals(self.oracle, rng, goal_mode, k)

    @property
    def z(self) -> np.ndarray:
        return np.where(self.fallen, 0.0, maze.WALL_HEIGHT) + Z_ABOVE

    def obs(self) -> np.ndarray:
        """(N, obs_dim): maze (x, y, vx, vy, t); fall (x, y, z, vx, vy, block dy, block dz, t);
        cam (x, y, cos h, sin h, vx, vy, t); t is the step count times 0.001 as in the ant."""
        t = self.t * 0.001
        if self.lay.name == "maze":
            cols = (self.x, self.y, self.vx, self.vy, t)
        elif self.lay.name == "fall":
            dz = np.where(self.dropped, -maze.BLOCK_SINK_Z, 0.0)
            cols = (self.x, self.y, self.z, self.vx, self.vy, self.block_y - self.block_y0, dz, t)
        else:
            cols = (self.x, self.y, np.cos(self.heading), np.sin(self.heading), self.vx, self.vy, t)
        return np.stack(cols, axis=-1)

    def distance(self, obs: np.ndarray) -> np.ndarray:
        diff = self.goal - obs[:, : self.oracle.goal_dim]
        return np.sqrt((diff * diff).sum(axis=-1))

    # -- dynamics ---------------------------------------------------------------------------
    def step(self, action: np.ndarray):
        a = np.asarray(action, dtype=float).reshape(self.n, self.act_dim)
        a = np.minimum(np.maximum(a, -1.0), 1.0)  # np.clip's overhead dominates at N = 1
        self.vx = DAMPING * self.vx + ACCEL * a[:, 0]
        self.vy = DAMPING * self.vy + ACCEL * a[:, 1]
        level = 2 * self.fallen + self.gate_open  # row of self.solid
        if self.has_gate:
            h = self.heading + TURN_RATE * a[:, 2]  # one turn is under pi: one wrap to (-pi, pi]
            self.heading = np.where(h > PI, h - TWO_PI, np.where(h <= -PI, h + TWO_PI, h))
        new_x, hit_x = self._through_grid(self.x, self.y, self.vx, level, axis=0)
        if self.has_pit:
            new_x, hit_block = self._block_as_wall_x(new_x)
            hit_x |= hit_block
        self.x, self.vx = new_x, np.where(hit_x, 0.0, self.vx)
        new_y, hit_y = self._through_grid(self.y, self.x, self.vy, level, axis=1)
        if self.has_pit:
            new_y, hit_block = self._block_y(new_y)
            hit_y |= hit_block
        self.y, self.vy = new_y, np.where(hit_y, 0.0, self.vy)
        if self.has_pit:
            self._fall()
        if self.has_gate:
            self.gate_open |= maze.cam_condition(np.stack([self.x, self.y], -1), self.heading)
        self.t += 1

    def _through_grid(self, pos, other, vel, level, axis):
        """Move `pos` by `vel` along `axis`; stop at the face of a solid cell. Returns (new, hit)."""
        s, o = maze.SCALING, self.lay.origin
        new = pos + vel
        sign = np.sign(vel)
        # Cell indices: the shifted coordinates are positive inside the grid, so truncation floors.
        lead = ((new + sign * HALF - o[axis]) / s + 0.5).astype(np.intp)  # the leading cell
        lo = ((other - HALF - o[1 - axis]) / s + 0.5).astype(np.intp)
        hi = ((other + HALF - o[1 - axis]) / s + 0.5).astype(np.intp)
        if axis == 0:
            hit = self.solid[level, lo, lead] | self.solid[level, hi, lead]
        else:
            hit = self.solid[level, lead, lo] | self.solid[level, lead, hi]
        face = o[axis] + s * lead - sign * (s / 2)
        return np.where(hit, face - sign * (HALF + EPS), new), hit

    def _block_overlap(self, x, y):
        """Where the footprint at (x, y) overlaps the block's footprint."""
        bx0, bx1 = self.block_x
        return ((x + HALF > bx0) & (x - HALF < bx1)
                & (y + HALF > self.block_y - self.block_half) & (y - HALF < self.block_y + self.block_half))

    def _block_is_wall(self):
        # Standing on the platform the block is a wall until it sinks; from the pit, after.
        return self.fallen == self.dropped

    def _block_as_wall_x(self, new_x):
        """Sideways the block never moves (its joint slides along y only): it stops the point."""
        hit = self._block_is_wall() & self._block_overlap(new_x, self.y)
        sign = np.sign(self.vx)
        face = np.where(sign > 0, self.block_x[0] - HALF - EPS, self.block_x[1] + HALF + EPS)
        return np.where(hit, face, new_x), hit

    def _block_y(self, new_y):
        """Along y a platform-level point pushes the block (within its slide range); a fallen one
        is stopped by a sunk block. Returns (new_y, hit) where hit means the point was stopped."""
        h, sign = self.block_half, np.sign(self.vy)
        contact = self._block_is_wall() & self._block_overlap(self.x, new_y)
        push = contact & ~self.fallen
        pen = np.where(sign > 0, new_y + HALF - (self.block_y - h), (self.block_y + h) - (new_y - HALF))
        y_lo, y_hi = self.block_y0 - maze.BLOCK_SLIDE_Y, self.block_y0 + maze.BLOCK_SLIDE_Y
        self.block_y = np.where(push, np.clip(self.block_y + sign * pen, y_lo, y_hi), self.block_y)
        face = np.where(sign > 0, self.block_y - h - HALF - EPS, self.block_y + h + HALF + EPS)
        stopped = contact & np.where(sign > 0, new_y > face, new_y < face)
        self.dropped |= self.block_y >= self.block_drop_y - 1e-9
        return np.where(stopped, face, new_y), stopped

    def _fall(self):
        """A platform-level point falls when its whole footprint is over the pit (and not on the
        sunk block); it cannot climb back: from below every non-pit cell is a wall."""
        c0, c1 = self._cell_index(self.x - HALF, 0), self._cell_index(self.x + HALF, 0)
        r0, r1 = self._cell_index(self.y - HALF, 1), self._cell_index(self.y + HALF, 1)
        p = self.over_pit
        over_pit = p[r0, c0] & p[r0, c1] & p[r1, c0] & p[r1, c1]
        on_bridge = self.dropped & self._block_overlap(self.x, self.y)
        self.fallen |= over_pit & ~on_bridge

    def _cell_index(self, v, axis):
        """Column (axis 0, from x) or row (axis 1, from y) of the cell holding `v`, clipped to the
        grid: `Layout.cell_of` one axis at a time."""
        k = np.floor((v - self.lay.origin[axis]) / maze.SCALING + 0.5).astype(np.intp)
        return np.minimum(np.maximum(k, 0), self._grid_max[axis])

    # -- the scalar path (a core of one) ----------------------------------------------------
    # `step` at N = 1 spends its time in numpy's per-call overhead (~1 us a call, ~40 calls a
    # step; 100+ with the block and pit), not in arithmetic. `step_one` applies the same rules
    # in Python floats on precomputed nested-list tables, reading and writing the same state
    # arrays. It mirrors `step` operation for operation (same expressions, same order), so both
    # give bit-identical trajectories; tests/envs/test_envs_point.py checks that over long
    # random and scripted rollouts of all three twins (walls, block push, drop, pit, gate).
    # A change to the rules goes into both methods.
    def step_one(self, action) -> tuple[np.ndarray, float]:
        """Step a core of one env in pure Python; returns (obs row, distance to the goal) as
        `obs()[0]` and `distance(obs())[0]` would after `step`."""
        a = np.asarray(action, dtype=float).reshape(self.act_dim).tolist()  # as `step`'s reshape
        S, HS, (ox, oy), solid = maze.SCALING, maze.SCALING / 2, self._origin, self._solid_lists
        x, y, vx, vy = self.x.item(0), self.y.item(0), self.vx.item(0), self.vy.item(0)
        vx = DAMPING * vx + ACCEL * min(max(a[0], -1.0), 1.0)
        vy = DAMPING * vy + ACCEL * min(max(a[1], -1.0), 1.0)
        fallen = dropped = gate_open = False
        if self.has_pit:
            fallen, dropped, block_y = self.fallen.item(0), self.dropped.item(0), self.block_y.item(0)
            (bx0, bx1), bh = self._block_x_floats, self.block_half
        if self.has_gate:
            gate_open = self.gate_open.item(0)
            h = self.heading.item(0) + TURN_RATE * min(max(a[2], -1.0), 1.0)
            h = h - TWO_PI if h > PI else (h + TWO_PI if h <= -PI else h)
        cells = solid[2 * fallen + gate_open]
        # x: the grid (`_through_grid`, axis 0), then the block as a wall (`_block_as_wall_x`).
        sign = (vx > 0) - (vx < 0)
        new = x + vx
        lead = int((new + sign * HALF - ox) / S + 0.5)
        lo, hi = int((y - HALF - oy) / S + 0.5), int((y + HALF - oy) / S + 0.5)
        hit = cells[lo][lead] or cells[hi][lead]
        if hit:
            new = ox + S * lead - sign * HS - sign * (HALF + EPS)
        if self.has_pit:
            block_is_wall = fallen == dropped
            if (block_is_wall and new + HALF > bx0 and new - HALF < bx1
                    and y + HALF > block_y - bh and y - HALF < block_y + bh):
                new, hit = (bx0 - HALF - EPS if sign > 0 else bx1 + HALF + EPS), True
        x = new
        if hit:
            vx = 0.0
        # y: the grid (axis 1), then the block pushed or stopping (`_block_y`).
        sign = (vy > 0) - (vy < 0)
        new = y + vy
        lead = int((new + sign * HALF - oy) / S + 0.5)
        lo, hi = int((x - HALF - ox) / S + 0.5), int((x + HALF - ox) / S + 0.5)
        hit = cells[lead][lo] or cells[lead][hi]
        if hit:
            new = oy + S * lead - sign * HS - sign * (HALF + EPS)
        if self.has_pit:
            if (block_is_wall and x + HALF > bx0 and x - HALF < bx1
                    and new + HALF > block_y - bh and new - HALF < block_y + bh):
                if not fallen:  # a push, within the slide range
                    pen = new + HALF - (block_y - bh) if sign > 0 else (block_y + bh) - (new - HALF)
                    block_y = min(max(block_y + sign * pen, self._block_y_lo), self._block_y_hi)
                    self.block_y[0] = block_y
                face = block_y - bh - HALF - EPS if sign > 0 else block_y + bh + HALF + EPS
                if (new > face) if sign > 0 else (new < face):
                    new, hit = face, True
            if not dropped and block_y >= self.block_drop_y - 1e-9:
                dropped = True
                self.dropped[0] = True
        y = new
        if hit:
            vy = 0.0
        # The pit (`_fall`) and the gate.
        if self.has_pit and not fallen:
            cx, cy = self._cell_index_one(x, 0), self._cell_index_one(y, 1)
            over = self._over_pit_lists
            over_pit = over[cy[0]][cx[0]] and over[cy[0]][cx[1]] and over[cy[1]][cx[0]] and over[cy[1]][cx[1]]
            on_bridge = (dropped and x + HALF > bx0 and x - HALF < bx1
                         and y + HALF > block_y - bh and y - HALF < block_y + bh)
            if over_pit and not on_bridge:
                fallen = True
                self.fallen[0] = True
        if self.has_gate:
            self.heading[0] = h
            if not gate_open and (self._cam_x[0] <= x <= self._cam_x[1] and y <= self._cam_y_high
                                  and self._cam_h[0] <= h <= self._cam_h[1]):
                gate_open = True
                self.gate_open[0] = True
        t = self.t.item(0) + 1
        self.x[0], self.y[0], self.vx[0], self.vy[0], self.t[0] = x, y, vx, vy, t
        # The observation and the distance, as `obs` and `distance`.
        goal = self.goal[0].tolist()
        dx, dy = goal[0] - x, goal[1] - y
        name = self.lay.name
        if name == "maze":
            return np.array((x, y, vx, vy, t * 0.001)), math.sqrt(dx * dx + dy * dy)
        if name == "fall":
            z = (0.0 if fallen else maze.WALL_HEIGHT) + Z_ABOVE
            dz = goal[2] - z
            obs = (x, y, z, vx, vy, block_y - self.block_y0, -maze.BLOCK_SINK_Z if dropped else 0.0, t * 0.001)
            return np.array(obs), math.sqrt(dx * dx + dy * dy + dz * dz)
        obs = (x, y, math.cos(h), math.sin(h), vx, vy, t * 0.001)
        return np.array(obs), math.sqrt(dx * dx + dy * dy)

    def _cell_index_one(self, v, axis):
        """`_cell_index` of one footprint's two edges v -+ HALF, in Python ints."""
        o, top = self._origin[axis], self._grid_max[axis]
        return tuple(min(max(math.floor((e - o) / maze.SCALING + 0.5), 0), top) for e in (v - HALF, v + HALF))

def _spaces(core: PointCore):
    obs = gym.spaces.Box(-np.inf, np.inf, shape=(core.obs_dim,), dtype=np.float64)
    act = gym.spaces.Box(-1.0, 1.0, shape=(core.act_dim,), dtype=np.float32)
    return obs, act


class PointMazeEnv(gym.Env):
    """One point twin as a gymnasium Env ("PointMaze-v0", "PointFall-v0", "PointMazeCam-v0").
    Reward -||goal - achieved||, success below 5, never terminated (TimeLimit 500 via make)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, env_id: str = "PointMaze-v0", goal_mode: str = "train", render_mode: str | None = None):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode {render_mode!r} is not supported; use None or 'rgb_array'")
        self.env_id = env_id
        self.core = PointCore(env_id, 1)
        self.oracle = self.core.oracle
        self._success_radius = self.oracle.success_radius
        self.goal_mode = check_goal_mode(goal_mode)
        self.render_mode = render_mode
        self.observation_space, self.action_space = _spaces(self.core)

    @property
    def goal(self) -> np.ndarray:
        return self.core.goal[0].copy()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.goal_mode = goal_mode_from(options, self.goal_mode)
        self.core.reset(self.np_random, None, self.goal_mode)
        obs = self.core.obs()
        return obs[0], self._info(obs)

    def step(self, action):
        obs, d = self.core.step_one(action)  # the scalar path: see PointCore.step_one
        info = {"success": d < self._success_radius, "distance": d, "goal": self.core.goal[0].copy()}
        return obs, -d, False, False, info

    def _info(self, obs):
        d = float(self.core.distance(obs)[0])
        return {"success": d < self.oracle.success_radius, "distance": d, "goal": self.goal}

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from matplotlib.figure import Figure
        from matplotlib.backends.backend_agg import FigureCanvasAgg

        fig = Figure(figsize=(4, 4), dpi=80)
        canvas = FigureCanvasAgg(fig)
        ax = fig.add_subplot()
        maze.draw_maze(ax, self.env_id, goal=self.goal)
        c = self.core
        if c.has_pit:
            x0, x1 = c.block_x
            ax.add_patch(__import__("matplotlib.patches", fromlist=["Rectangle"]).Rectangle(
                (x0, c.block_y[0] - c.block_half), x1 - x0, 2 * c.block_half,
                facecolor="none", edgecolor="red", lw=2))
        ax.plot(c.x[0], c.y[0], "o", color="tab:orange", ms=6)
        canvas.draw()
        return np.asarray(canvas.buffer_rgba())[..., :3].copy()


class PointVecEnv(VectorEnv):
    """N point twins stepped together in numpy (no Python loop over envs). Same semantics as
    `PointMazeEnv` under `gymnasium.make`; the 500-step limit truncates and the env resets on
    the next step (gymnasium's NEXT_STEP autoreset: that step ignores its action, returns the
    first observation of the new episode with reward 0)."""

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(self, env_id: str = "PointMaze-v0", num_envs: int = 1, goal_mode: str = "train",
                 max_episode_steps: int | None = None, seed: int | None = None, render_mode: str | None = None):
        if num_envs < 1:
            raise ValueError(f"num_envs must be at least 1, got {num_envs}")
        if render_mode is not None:
            raise ValueError(f"PointVecEnv does not render (got render_mode {render_mode!r})")
        self.env_id = env_id
        self.num_envs = int(num_envs)
        self.core = PointCore(env_id, num_envs)
        self.oracle = self.core.oracle
        self.goal_mode = check_goal_mode(goal_mode)
        self.max_episode_steps = self.oracle.max_episode_steps if max_episode_steps is None else max_episode_steps
        self.single_observation_space, self.single_action_space = _spaces(self.core)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._autoreset = np.zeros(num_envs, bool)
        self._np_random, self._np_random_seed = gym.utils.seeding.np_random(seed)
        self._seed_on_reset = seed

    @property
    def goal(self) -> np.ndarray:
        return self.core.goal.copy()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is None and self._seed_on_reset is not None:
            seed, self._seed_on_reset = self._seed_on_reset, None
        super().reset(seed=seed)
        self.goal_mode = goal_mode_from(options, self.goal_mode)
        self.core.reset(self.np_random, None, self.goal_mode)
        self._autoreset[:] = False
        obs = self.core.obs()
        return obs, self._info(obs)

    def step(self, actions):
        core = self.core
        core.step(actions)
        restart = self._autoreset
        if restart.any():
            core.reset(self.np_random, restart, self.goal_mode)
        obs = core.obs()
        info = self._info(obs)
        reward = np.where(restart, 0.0, -info["distance"])
        truncated = (core.t >= self.max_episode_steps) & ~restart
        terminated = np.zeros(self.num_envs, bool)
        self._autoreset = truncated | terminated
        return obs, reward, terminated, truncated, info

    def _info(self, obs):
        d = self.core.distance(obs)
        return {"success": d < self.oracle.success_radius, "distance": d, "goal": self.core.goal.copy()}
