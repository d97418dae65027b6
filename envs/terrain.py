"""The floor: a MuJoCo height field, and reading its height under any point.

The floor is always an hfield. A flat floor is an hfield of zeros; terrains (slopes, stairs,
discrete blocks) only change its data. Heights are read from the same array by interpolation,
never by ray casting, so the base-height reward, the geometric trunk/thigh contact check and
privileged height samples cost a few gathers.

MuJoCo's hfield convention: the elevation array has shape (nrow, ncol); row r runs along y and
column c along x, vertex (r, c) sits at
    x = (2 c / (ncol - 1) - 1) * size_x,   y = (2 r / (nrow - 1) - 1) * size_y
relative to the hfield geom, and its height is elevation[r, c] * size_z. Here the geom sits at
the world origin and heights are stored in metres with size_z = 1.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

TERRAIN_NAMES = ("flat",)


@dataclasses.dataclass(frozen=True)
class HeightField:
    """Elevation of the floor in metres, on a regular grid centred on the world origin."""

    heights: np.ndarray  # (nrow, ncol) metres
    half_size_x: float  # m, the grid spans [-half_size_x, half_size_x] in x
    half_size_y: float  # m
    base_depth: float = 0.5  # m, how far the hfield's solid extends below its lowest point

    @property
    def nrow(self) -> int:
        return self.heights.shape[0]

    @property
    def ncol(self) -> int:
        return self.heights.shape[1]


def flat_heightfield(half_size: float = 50.0, cells: int = 20) -> HeightField:
    """A flat floor. A coarse grid is enough: MJX's hfield collision cost depends on how many
    cells a foot overlaps, not on the grid size."""
    return HeightField(np.zeros((cells + 1, cells + 1), np.float32), half_size, half_size)


def make_heightfield(name: str) -> HeightField:
    if name == "flat":
        return flat_heightfield()
    raise ValueError(f"terrain: unknown terrain {name!r}; choose one of {TERRAIN_NAMES}")


def ground_height(
    heights: jnp.ndarray, half_size_x: float, half_size_y: float, xy: jnp.ndarray
) -> jnp.ndarray:
    """Height of the floor under world points xy (..., 2), by bilinear interpolation.

    Points outside the grid read the nearest edge. (MuJoCo triangulates each cell; on flat
    cells and on cells whose four corners share one plane the two readings agree.)
    """
    nrow, ncol = heights.shape
    col = (xy[..., 0] / half_size_x + 1.0) * 0.5 * (ncol - 1)
    row = (xy[..., 1] / half_size_y + 1.0) * 0.5 * (nrow - 1)
    col = jnp.clip(col, 0.0, ncol - 1.0)
    row = jnp.clip(row, 0.0, nrow - 1.0)
    c0 = jnp.clip(jnp.floor(col).astype(jnp.int32), 0, ncol - 2)
    r0 = jnp.clip(jnp.floor(row).astype(jnp.int32), 0, nrow - 2)
    tc, tr = col - c0, row - r0
    h00 = heights[r0, c0]
    h01 = heights[r0, c0 + 1]
    h10 = heights[r0 + 1, c0]
    h11 = heights[r0 + 1, c0 + 1]
    return (1 - tr) * ((1 - tc) * h00 + tc * h01) + tr * ((1 - tc) * h10 + tc * h11)
