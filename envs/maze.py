"""Maze geometry of the HIRO-style tasks, from one grid per task.

Everything that has a position in the maze is derived here from the grid: the MuJoCo walls
(`envs.ant`), the point twins' collision grid (`envs.point`) and the top-down drawing
(`draw_maze`) that STAR's partition plots draw over. Coordinates are those of the reference:
cell (i, j) is centred at (j * S - x0, i * S - y0) with S = 8 and the robot's cell at (0, 0).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SCALING = 8.0  # S: side of one grid cell
WALL_HEIGHT = 0.5 * SCALING  # walls (and Fall's platforms) are 4 tall

# Cell codes of the layout grids. The reference writes 1, 0, -1 and letters; so do we.
FREE, WALL, PIT, BLOCK, GATE = 0, 1, -1, 2, 3
_CODES = {0: FREE, 1: WALL, -1: PIT, "r": FREE, "B": BLOCK, "G": GATE}

# The reference's grids (rows are y, columns x; "r" is the robot's start cell).
GRIDS: dict[str, tuple[tuple, ...]] = {
    "maze": (
        (1, 1, 1, 1, 1),
        (1, "r", 0, 0, 1),
        (1, 1, 1, 0, 1),
        (1, 0, 0, 0, 1),
        (1, 1, 1, 1, 1),
    ),
    "fall": (
        (1, 1, 1, 1),
        (1, "r", 0, 1),
        (1, 0, "B", 1),
        (1, -1, -1, 1),
        (1, 0, 0, 1),
        (1, 1, 1, 1),
    ),
    # Ant Maze with cell (16, 8) closed by a gate that opens under the camera condition.
    "cam": (
        (1, 1, 1, 1, 1),
        (1, "r", 0, 0, 1),
        (1, 1, 1, "G", 1),
        (1, 0, 0, 0, 1),
        (1, 1, 1, 1, 1),
    ),
}

# Which grid each registered id uses; the point twins share the ant's maze.
ENV_MAZES = {
    "AntMaze-v0": "maze", "AntFall-v0": "fall", "AntMazeCam-v0": "cam",
    "PointMaze-v0": "maze", "PointFall-v0": "fall", "PointMazeCam-v0": "cam",
}

# Ant Fall's movable block slides along +-y by one cell and sinks by one wall height.
BLOCK_SHRINK = 0.99
BLOCK_SLIDE_Y = SCALING
BLOCK_SINK_Z = WALL_HEIGHT

# Ant Maze Cam's gate condition (reference code): torso in [16, 20] x (-inf, 8] with heading
# (atan2 of the torso x-axis projected on the xy plane) in [-1, 0].
CAM_REGION_LOW = (16.0, -np.inf)
CAM_REGION_HIGH = (20.0, 8.0)
CAM_HEADING_RANGE = (-1.0, 0.0)


def maze_name(env_id: str) -> str:
    """The grid name ("maze", "fall", "cam") of a registered env id, or of a grid name itself."""
    if env_id in GRIDS:
        return env_id
    try:
        return ENV_MAZES[env_id]
    except KeyError:
        raise ValueError(
            f"unknown env id {env_id!r}; known ids: {sorted(ENV_MAZES)} (or grid names {sorted(GRIDS)})"
        ) from None


@dataclass(frozen=True)
class Layout:
    """One maze grid in world coordinates. `codes[i, j]` is the cell at row i (y), column j (x)."""

    name: str
    codes: np.ndarray  # (rows, cols) int8 of FREE/WALL/PIT/BLOCK/GATE
    origin: np.ndarray  # (2,) world xy of cell (0, 0)'s centre: (-x0, -y0)

    @property
    def elevated(self) -> bool:
        """Fall-type mazes stand on 4-tall platforms so that the pit can be a drop."""
        return bool((self.codes == PIT).any())

    def centre(self, i: int, j: int) -> np.ndarray:
        return self.origin + SCALING * np.array([j, i], dtype=float)

    def cell_boxes(self, code: int) -> np.ndarray:
        """(n, 2, 2) xy boxes [[x_lo, y_lo], [x_hi, y_hi]] of every cell with this code."""
        cells = np.argwhere(self.codes == code)
        centres = self.origin + SCALING * cells[:, ::-1].astype(float)  # (n, 2) as (x, y)
        half = SCALING / 2
        return np.stack([centres - half, centres + half], axis=1).reshape(-1, 2, 2)

    def cell_of(self, xy: np.ndarray) -> np.ndarray:
        """Integer (row, col) of the cell holding each point of `xy` (..., 2), clipped to the grid."""
        jj = np.floor((xy[..., 0] - self.origin[0]) / SCALING + 0.5).astype(np.intp)
        ii = np.floor((xy[..., 1] - self.origin[1]) / SCALING + 0.5).astype(np.intp)
        rows, cols = self.codes.shape
        return np.stack([np.clip(ii, 0, rows - 1), np.clip(jj, 0, cols - 1)], axis=-1)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The xy box of the walkable interior (the grid minus its outer wall ring)."""
        rows, cols = self.codes.shape
        low = self.origin + SCALING * (1 - 0.5)
        high = self.origin + SCALING * (np.array([cols, rows]) - 1 - 0.5)
        return low, high


def layout(env_id: str) -> Layout:
    """The `Layout` of a registered env id (or grid name)."""
    name = maze_name(env_id)
    grid = GRIDS[name]
    codes = np.array([[_CODES[c] for c in row] for row in grid], dtype=np.int8)
    (start,) = [(i, row.index("r")) for i, row in enumerate(grid) if "r" in row]
    origin = -SCALING * np.array([start[1], start[0]], dtype=float)
    return Layout(name=name, codes=codes, origin=origin)


def wall_boxes(env_id: str) -> np.ndarray:
    """(n, 2, 2) xy boxes of the fixed walls (Cam's gate is `gate_box`, Fall's block `block_box`)."""
    return layout(env_id).cell_boxes(WALL)


def pit_box(env_id: str) -> np.ndarray | None:
    """The xy box [[x_lo, y_lo], [x_hi, y_hi]] covering the pit cells, or None without a pit."""
    boxes = layout(env_id).cell_boxes(PIT)
    if len(boxes) == 0:
        return None
    low, high = boxes[:, 0].min(axis=0), boxes[:, 1].max(axis=0)
    # The drop logic of both twins treats the pit as one rectangle: make sure it is one.
    assert np.isclose((high - low).prod(), len(boxes) * SCALING**2), "pit cells must form a rectangle"
    return np.stack([low, high])


def block_box(env_id: str) -> np.ndarray | None:
    """The movable block's initial xy footprint (already shrunk to 0.99 of a cell), or None."""
    boxes = layout(env_id).cell_boxes(BLOCK)
    if len(boxes) == 0:
        return None
    centre = boxes[0].mean(axis=0)
    half = BLOCK_SHRINK * SCALING / 2
    return np.stack([centre - half, centre + half])


def gate_box(env_id: str) -> np.ndarray | None:
    """The xy box of Cam's gate cell, or None without a gate."""
    boxes = layout(env_id).cell_boxes(GATE)
    return boxes[0] if len(boxes) else None


def heading_of_quaternion(quat: np.ndarray) -> np.ndarray:
    """atan2 of the body x-axis projected on the xy plane, for quaternions (..., 4) as (w, x, y, z)."""
    w, x, y, z = np.moveaxis(np.asarray(quat, dtype=float), -1, 0)
    return np.arctan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z))


def cam_condition(xy: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """True where the camera gate opens: the reference's region-plus-heading test, batched."""
    xy = np.asarray(xy, dtype=float)
    heading = np.asarray(heading, dtype=float)
    x, y = xy[..., 0], xy[..., 1]
    return (
        (x >= CAM_REGION_LOW[0]) & (x <= CAM_REGION_HIGH[0]) & (y <= CAM_REGION_HIGH[1])
        & (heading >= CAM_HEADING_RANGE[0]) & (heading <= CAM_HEADING_RANGE[1])
    )


def draw_maze(ax, env_id: str, *, goal=None, show_start: bool = True, legend: bool = False):
    """Draw the layout top-down on a matplotlib Axes in world xy: walls, pit, block, gate, the
    start and the evaluation goal (or `goal`). Returns the Axes; STAR's partition plots draw on it."""
    from matplotlib.patches import Rectangle

    from .spec import oracle  # the evaluation goal is task metadata, kept in one place

    lay = layout(env_id)
    styles = [
        (WALL, dict(facecolor="0.35", edgecolor="0.2"), "wall"),
        (PIT, dict(facecolor="black", edgecolor="none", alpha=0.85), "pit"),
        (GATE, dict(facecolor="gold", edgecolor="darkgoldenrod", hatch="//"), "gate"),
    ]
    for code, style, label in styles:
        for k, (lo, hi) in enumerate(lay.cell_boxes(code)):
            ax.add_patch(Rectangle(lo, *(hi - lo), label=label if k == 0 else None, **style))
    if lay.elevated:  # Fall: shade the platforms under the walkable cells
        for code in (FREE, BLOCK):
            for lo, hi in lay.cell_boxes(code):
                ax.add_patch(Rectangle(lo, *(hi - lo), facecolor="0.85", edgecolor="none", zorder=0))
    block = block_box(env_id)
    if block is not None:
        ax.add_patch(Rectangle(block[0], *(block[1] - block[0]), facecolor="firebrick",
                               edgecolor="darkred", alpha=0.8, label="block"))
    if lay.name == "cam":
        lo, hi = CAM_REGION_LOW[0], CAM_REGION_HIGH
        y_lo = lay.bounds()[0][1]
        ax.add_patch(Rectangle((lo, y_lo), hi[0] - lo, hi[1] - y_lo, facecolor="red", alpha=0.25,
                               edgecolor="red", label="camera spot"))
    if show_start:
        ax.plot(0.0, 0.0, marker="o", color="tab:blue", ms=8, ls="none", label="start")
    target = oracle(env_id).eval_goal if goal is None else np.asarray(goal)
    ax.plot(target[0], target[1], marker="*", color="tab:green", ms=14, ls="none", label="goal")
    rows, cols = lay.codes.shape
    ax.set_xlim(lay.origin[0] - SCALING / 2, lay.origin[0] + SCALING * (cols - 0.5))
    ax.set_ylim(lay.origin[1] - SCALING / 2, lay.origin[1] + SCALING * (rows - 0.5))
    ax.set_aspect("equal")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    if legend:
        ax.legend(loc="upper right", fontsize="small", framealpha=0.9)
    return ax
