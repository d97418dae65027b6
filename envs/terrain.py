"""The floor: terrain tiles, the tile map with its curriculum, and reading heights from it.

The floor is always one MuJoCo height field. A flat floor is an hfield of zeros; the training
map (Appendix C.2: slopes, stairs, discrete height fields) is a grid of tiles in one hfield,
rows = difficulty levels, columns = terrain types. Heights are read from the same array the
simulator collides with, by the same triangulation, never by ray casting: the base-height
reward, the geometric fall check, foot contacts and the critic's height samples cost a few
gathers.

MuJoCo's hfield convention: the elevation array has shape (nrow, ncol); row r runs along y and
column c along x, vertex (r, c) sits at
    x = (2 c / (ncol - 1) - 1) * size_x,   y = (2 r / (nrow - 1) - 1) * size_y
relative to the hfield geom. Each cell is split into two triangles along the diagonal from
vertex (r, c) to (r + 1, c + 1) (MJX's hfield prisms, collision_convex._hfield_collision).
MuJoCo rescales elevation data to [0, 1] at compile time; `hfield_model_data` says how to
store metres so that the geom reproduces them exactly.

Tile conventions (legged_gym's, whose curriculum the paper's follows):
  * every tile is `tile_size` metres square, its border at height 0 (but for roughness), with a
    flat platform of `platform_size` metres at its centre where robots spawn;
  * "up" tiles have their platform at the bottom (a pit): a robot leaving its spawn climbs;
    "down" tiles have it on top: the robot descends;
  * difficulty d in [0, 1]: slope gradient 0.4 d, stair step 0.05 + 0.18 d m (0.05 to 0.23),
    discrete block height up to 0.05 + 0.2 d m; level k of N has difficulty k / N.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

TILE_TYPES = ("slope_up", "slope_down", "rough_slope_up", "rough_slope_down",
              "stairs_up", "stairs_down", "discrete")
# `AliengoConfig.terrain`: the flat floor, the curriculum map, or one tile type everywhere at
# a fixed difficulty (evaluation).
TERRAIN_NAMES = ("flat", "curriculum") + TILE_TYPES

# Difficulty -> geometry (legged_gym's terrain.py ranges).
MAX_SLOPE_GRADIENT = 0.4  # rise over run at difficulty 1 (21.8 degrees)
STEP_HEIGHT_RANGE = (0.05, 0.23)  # m, stair riser at difficulty 0 and 1
DISCRETE_HEIGHT_RANGE = (0.05, 0.25)  # m, the largest block height at difficulty 0 and 1
ROUGHNESS = 0.05  # m, rough slopes add uniform noise in [-ROUGHNESS, ROUGHNESS]
ROUGHNESS_CELL = 0.2  # m, the noise is drawn on this grid and interpolated
ROUGHNESS_FADE = 0.5  # m, the noise grows from 0 at the platform's edge to full over this
STEP_WIDTH = 0.3  # m, stair tread
DISCRETE_BLOCKS = 20  # rectangles per tile
DISCRETE_BLOCK_SIZE = (1.0, 2.0)  # m, side lengths drawn uniformly in this range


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


def hfield_model_data(heightfield: HeightField) -> tuple[np.ndarray, float, float, float]:
    """(elevation in [0, 1], size_z, geom z offset, base depth) that make a MuJoCo hfield
    geom reproduce `heights` in metres: MuJoCo maps its data's min to 0 and max to 1."""
    h = heightfield.heights.astype(np.float64)
    low, span = float(h.min()), float(h.max() - h.min())
    if span < 1e-9:  # flat: any size_z will do
        return np.zeros_like(h, np.float32), 1.0, low, heightfield.base_depth
    return ((h - low) / span).astype(np.float32), span, low, heightfield.base_depth


def flat_heightfield(half_size: float = 50.0, cells: int = 20) -> HeightField:
    """A flat floor. A coarse grid is enough: MJX collides a foot with the cells its bounding
    sphere overlaps (2 x 2 whatever the cell size), so grid size does not change the cost."""
    return HeightField(np.zeros((cells + 1, cells + 1), np.float32), half_size, half_size)


# ---------------------------------------------------------------------------------------------
# Tiles. Each generator returns (n, n) heights in metres, n = tile_size / resolution + 1
# vertices, row index along y, column index along x, as the hfield.
# ---------------------------------------------------------------------------------------------


def _edge_distance(n: int, resolution: float) -> np.ndarray:
    """(n, n) distance of each vertex to the nearest tile edge, m: the pyramid coordinate."""
    coord = np.arange(n) * resolution
    to_edge = np.minimum(coord, coord[-1] - coord)
    return np.minimum(to_edge[:, None], to_edge[None, :])


def _platform_distance(tile_size: float, platform_size: float) -> float:
    """Edge distance at which the central platform starts."""
    return 0.5 * (tile_size - platform_size)


def slope_tile(difficulty: float, up: bool, tile_size: float, resolution: float,
               platform_size: float) -> np.ndarray:
    """A pyramid of four planar faces with gradient 0.4 d around a flat platform."""
    n = int(round(tile_size / resolution)) + 1
    gradient = MAX_SLOPE_GRADIENT * difficulty
    rise = np.minimum(_edge_distance(n, resolution), _platform_distance(tile_size, platform_size))
    return ((-1.0 if up else 1.0) * gradient * rise).astype(np.float32)


def roughness(n: int, resolution: float, rng: np.random.Generator) -> np.ndarray:
    """(n, n) uniform noise of amplitude ROUGHNESS drawn every ROUGHNESS_CELL, interpolated
    bilinearly (noise at every vertex would make 0.1 m spikes a foot gets caught in)."""
    coarse_n = max(2, int(np.ceil((n - 1) * resolution / ROUGHNESS_CELL)) + 1)
    coarse = rng.uniform(-ROUGHNESS, ROUGHNESS, (coarse_n, coarse_n))
    at = np.arange(n) * resolution / ROUGHNESS_CELL  # vertex positions on the coarse grid
    i0 = np.minimum(np.floor(at).astype(int), coarse_n - 2)
    t = at - i0
    along_rows = coarse[i0] * (1 - t)[:, None] + coarse[i0 + 1] * t[:, None]  # (n, coarse_n)
    return along_rows[:, i0] * (1 - t)[None] + along_rows[:, i0 + 1] * t[None]


def rough_slope_tile(difficulty: float, up: bool, tile_size: float, resolution: float,
                     platform_size: float, rng: np.random.Generator) -> np.ndarray:
    """A slope with ROUGHNESS noise that fades in over ROUGHNESS_FADE m off the platform: the
    spawn stays flat (measured: spawned on +-5 cm noise, feet up to 6 cm apart in height, a
    robot at zero action rolled over within 1.5 s on 8 of the map's 40 rough tiles)."""
    base = slope_tile(difficulty, up, tile_size, resolution, platform_size)
    n = base.shape[0]
    off_platform = _platform_distance(tile_size, platform_size) - _edge_distance(n, resolution)
    fade = np.clip(off_platform / ROUGHNESS_FADE, 0.0, 1.0)
    return (base + fade * roughness(n, resolution, rng)).astype(np.float32)


def stair_step_height(difficulty: float) -> float:
    low, high = STEP_HEIGHT_RANGE
    return low + (high - low) * difficulty


def stairs_tile(difficulty: float, up: bool, tile_size: float, resolution: float,
                platform_size: float) -> np.ndarray:
    """Pyramid stairs: rings of STEP_WIDTH treads rising (down tiles) or sinking (up tiles)
    by one step height towards the platform."""
    n = int(round(tile_size / resolution)) + 1
    rise = np.minimum(_edge_distance(n, resolution), _platform_distance(tile_size, platform_size))
    # Tread k covers edge distances [k w, (k + 1) w); the small epsilon keeps vertices that
    # sit exactly on a tread boundary on the upper tread, whatever the float rounding.
    steps = np.floor(rise / STEP_WIDTH + 1e-6)
    return ((-1.0 if up else 1.0) * stair_step_height(difficulty) * steps).astype(np.float32)


def discrete_max_height(difficulty: float) -> float:
    low, high = DISCRETE_HEIGHT_RANGE
    return low + (high - low) * difficulty


def discrete_tile(difficulty: float, tile_size: float, resolution: float,
                  platform_size: float, rng: np.random.Generator) -> np.ndarray:
    """DISCRETE_BLOCKS rectangles of random size and height in [-h, h], h = 0.05 + 0.2 d,
    laid on a flat tile (later blocks cover earlier ones), the central platform left flat."""
    n = int(round(tile_size / resolution)) + 1
    heights = np.zeros((n, n), np.float32)
    max_height = discrete_max_height(difficulty)
    for _ in range(DISCRETE_BLOCKS):
        width, length = rng.uniform(*DISCRETE_BLOCK_SIZE, size=2) / resolution
        r0 = rng.integers(0, n - 1)
        c0 = rng.integers(0, n - 1)
        heights[r0:r0 + int(width) + 1, c0:c0 + int(length) + 1] = rng.uniform(
            -max_height, max_height)
    platform = _edge_distance(n, resolution) >= _platform_distance(tile_size, platform_size)
    heights[platform] = 0.0
    return heights


def make_tile(kind: str, difficulty: float, tile_size: float, resolution: float,
              platform_size: float, rng: np.random.Generator) -> np.ndarray:
    if kind not in TILE_TYPES:
        raise ValueError(f"unknown tile type {kind!r}; choose one of {TILE_TYPES}")
    up = kind.endswith("_up")
    if kind in ("slope_up", "slope_down"):
        return slope_tile(difficulty, up, tile_size, resolution, platform_size)
    if kind in ("rough_slope_up", "rough_slope_down"):
        return rough_slope_tile(difficulty, up, tile_size, resolution, platform_size, rng)
    if kind in ("stairs_up", "stairs_down"):
        return stairs_tile(difficulty, up, tile_size, resolution, platform_size)
    return discrete_tile(difficulty, tile_size, resolution, platform_size, rng)


# ---------------------------------------------------------------------------------------------
# The tile map
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class TerrainMapConfig:
    """Layout of the curriculum map (legged_gym's defaults: 10 levels x 20 columns of 8 m)."""

    num_levels: int = 10  # rows; level k has difficulty k / num_levels
    num_columns: int = 20
    # Share of the columns given to each tile type (legged_gym's: smooth slope 0.1, rough
    # slope 0.1, stairs up 0.35, stairs down 0.25, discrete 0.2).
    proportions: tuple[tuple[str, float], ...] = (
        ("slope_up", 0.05), ("slope_down", 0.05), ("rough_slope_up", 0.05),
        ("rough_slope_down", 0.05), ("stairs_up", 0.35), ("stairs_down", 0.25),
        ("discrete", 0.2))
    tile_size: float = 8.0  # m
    resolution: float = 0.1  # m between hfield vertices
    platform_size: float = 3.0  # m, flat square at each tile's centre
    border: float = 20.0  # m of flat floor around the tiles (a 20 s episode at 1 m/s)
    max_init_level: int = 5  # reset draws levels in [0, max_init_level] (legged_gym's 5)
    seed: int = 0  # the random parts of tiles (roughness, blocks)

    def __post_init__(self):
        if self.num_levels < 1 or self.num_columns < 1:
            raise ValueError("terrain_map: num_levels and num_columns must be >= 1")
        if not 0 <= self.max_init_level < self.num_levels:
            raise ValueError(
                f"terrain_map.max_init_level: must be in [0, {self.num_levels - 1}], "
                f"got {self.max_init_level}")
        for name, weight in self.proportions:
            if name not in TILE_TYPES:
                raise ValueError(f"terrain_map.proportions: unknown tile type {name!r}; "
                                 f"choose from {TILE_TYPES}")
            if weight < 0:
                raise ValueError(f"terrain_map.proportions: {name} has a negative weight")
        if sum(w for _, w in self.proportions) <= 0:
            raise ValueError("terrain_map.proportions: weights must sum to > 0")
        steps = self.tile_size / self.resolution
        if self.resolution <= 0 or abs(steps - round(steps)) > 1e-6:
            raise ValueError("terrain_map: tile_size must be a whole number of resolution steps")
        if not 0 <= self.platform_size < self.tile_size:
            raise ValueError("terrain_map.platform_size: must be in [0, tile_size)")
        if self.border < 0:
            raise ValueError("terrain_map.border: must be >= 0")


def column_types(config: TerrainMapConfig) -> tuple[str, ...]:
    """The tile type of each column: proportions turned into whole columns (largest
    remainder), in the order the proportions list them."""
    weights = np.array([w for _, w in config.proportions], np.float64)
    share = weights / weights.sum() * config.num_columns
    counts = np.floor(share).astype(int)
    for i in np.argsort(-(share - counts), kind="stable")[: config.num_columns - counts.sum()]:
        counts[i] += 1
    return tuple(name for (name, _), k in zip(config.proportions, counts) for _ in range(k))


@dataclasses.dataclass(frozen=True)
class TerrainMap:
    """The floor's height field and where its tiles are. Tile (level i, column j) is centred
    at tile_origins[i, j]; levels run along +y, columns along +x."""

    heightfield: HeightField
    tile_origins: np.ndarray  # (num_levels, num_columns, 3) world xyz, z = platform height
    column_types: tuple[str, ...]  # (num_columns,)
    difficulties: np.ndarray  # (num_levels,)
    tile_size: float  # m
    curriculum: bool  # whether levels move with the robots' progress

    @property
    def num_levels(self) -> int:
        return self.tile_origins.shape[0]

    @property
    def num_columns(self) -> int:
        return self.tile_origins.shape[1]


def build_map(levels: np.ndarray, kinds: tuple[str, ...], config: TerrainMapConfig,
              curriculum: bool) -> TerrainMap:
    """Tiles of the given difficulty per level (rows) and type per column, in one hfield with a
    flat border, centred on the world origin."""
    rng = np.random.default_rng(config.seed)
    n = int(round(config.tile_size / config.resolution))  # cells per tile
    border = int(round(config.border / config.resolution))
    num_levels, num_columns = len(levels), len(kinds)
    heights = np.zeros((num_levels * n + 2 * border + 1, num_columns * n + 2 * border + 1),
                       np.float32)  # (vertex rows along y, vertex columns along x)
    for i, difficulty in enumerate(levels):
        for j, kind in enumerate(kinds):
            tile = make_tile(kind, float(difficulty), config.tile_size, config.resolution,
                             config.platform_size, rng)
            r, c = border + i * n, border + j * n
            heights[r:r + n + 1, c:c + n + 1] = tile
    half_x = 0.5 * (heights.shape[1] - 1) * config.resolution
    half_y = 0.5 * (heights.shape[0] - 1) * config.resolution
    depth = max(0.5, 0.5 - float(heights.min()))
    field = HeightField(heights, half_x, half_y, base_depth=depth)
    origins = np.zeros((num_levels, num_columns, 3), np.float32)
    for i in range(num_levels):
        for j in range(num_columns):
            x = -half_x + config.border + (j + 0.5) * config.tile_size
            y = -half_y + config.border + (i + 0.5) * config.tile_size
            centre = heights[border + i * n + n // 2, border + j * n + n // 2]
            origins[i, j] = (x, y, centre)
    return TerrainMap(field, origins, tuple(kinds), np.asarray(levels, np.float32),
                      config.tile_size, curriculum)


def curriculum_map(config: TerrainMapConfig = TerrainMapConfig()) -> TerrainMap:
    """The training map: level k of N at difficulty k / N, columns typed by proportions."""
    levels = np.arange(config.num_levels) / config.num_levels
    return build_map(levels, column_types(config), config, curriculum=True)


def single_type_map(kind: str, difficulty: float,
                    config: TerrainMapConfig = TerrainMapConfig()) -> TerrainMap:
    """Evaluation: a 4 x 4 grid of one tile type at one difficulty (tiles differ only in their
    random parts; `config` gives tile size, resolution, border and seed), no curriculum."""
    config = dataclasses.replace(config, num_levels=4, num_columns=4, max_init_level=3,
                                 proportions=((kind, 1.0),))
    levels = np.full(config.num_levels, difficulty)
    return build_map(levels, (kind,) * config.num_columns, config, curriculum=False)


def flat_map() -> TerrainMap:
    return TerrainMap(flat_heightfield(), np.zeros((1, 1, 3), np.float32), ("flat",),
                      np.zeros(1, np.float32), 8.0, curriculum=False)


def make_map(name: str, difficulty: float = 0.5,
             config: TerrainMapConfig = TerrainMapConfig()) -> TerrainMap:
    """`AliengoConfig.terrain` -> its map: "flat", "curriculum" or a tile type at `difficulty`."""
    if name == "flat":
        return flat_map()
    if name == "curriculum":
        return curriculum_map(config)
    if name in TILE_TYPES:
        return single_type_map(name, difficulty, config)
    raise ValueError(f"terrain: unknown terrain {name!r}; choose one of {TERRAIN_NAMES}")


# ---------------------------------------------------------------------------------------------
# Reading heights (jittable)
# ---------------------------------------------------------------------------------------------


def ground_height(
    heights: jnp.ndarray, half_size_x: float, half_size_y: float, xy: jnp.ndarray
) -> jnp.ndarray:
    """Height of the floor under world points xy (..., 2), on MuJoCo's triangulated surface.

    Points outside the grid read the nearest edge.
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
    h01 = heights[r0, c0 + 1]  # one column along +x
    h10 = heights[r0 + 1, c0]  # one row along +y
    h11 = heights[r0 + 1, c0 + 1]
    # Below the diagonal (tc >= tr) the triangle is (00, 01, 11), above it (00, 10, 11).
    below = h00 + tc * (h01 - h00) + tr * (h11 - h01)
    above = h00 + tr * (h10 - h00) + tc * (h11 - h10)
    return jnp.where(tc >= tr, below, above)


# Height samples for the privileged observation: a grid in the robot's yaw frame (legged_gym's
# measured points), 17 x 11 = 187 points, 0.1 m apart, 1.6 m long and 1.0 m wide.
HEIGHT_SAMPLE_X = np.linspace(-0.8, 0.8, 17, dtype=np.float32)
HEIGHT_SAMPLE_Y = np.linspace(-0.5, 0.5, 11, dtype=np.float32)
HEIGHT_SAMPLE_POINTS = np.stack(
    np.meshgrid(HEIGHT_SAMPLE_X, HEIGHT_SAMPLE_Y, indexing="ij"), -1).reshape(-1, 2)  # (187, 2)


def height_sample_points(base_xy: jnp.ndarray, yaw: jnp.ndarray) -> jnp.ndarray:
    """(187, 2) world xy of the sample grid around a base at base_xy (2,) facing yaw."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    rotation = jnp.array([[c, -s], [s, c]])
    return base_xy + HEIGHT_SAMPLE_POINTS @ rotation.T


# ---------------------------------------------------------------------------------------------
# Curriculum (legged_gym's rule)
# ---------------------------------------------------------------------------------------------


def curriculum_move(distance: jnp.ndarray, command_distance: jnp.ndarray,
                    tile_size: float) -> jnp.ndarray:
    """-1, 0 or +1 level for a robot that walked `distance` m from its tile centre in an
    episode whose command asked for `command_distance` m: up when it walked more than half a
    tile, down when it walked less than half of what it was asked."""
    up = distance > 0.5 * tile_size
    down = ~up & (distance < 0.5 * command_distance)
    return jnp.where(up, 1, jnp.where(down, -1, 0)).astype(jnp.int32)


def next_level(level: jnp.ndarray, move: jnp.ndarray, num_levels: int,
               rng: jax.Array) -> jnp.ndarray:
    """Apply a move; a robot that clears the top level goes to a random level, none goes
    below level 0."""
    moved = jnp.maximum(level + move, 0)
    random_level = jax.random.randint(rng, jnp.shape(moved), 0, num_levels)
    return jnp.where(moved >= num_levels, random_level, moved).astype(jnp.int32)


# ---------------------------------------------------------------------------------------------
# Picture of a map
# ---------------------------------------------------------------------------------------------


def plot_map(terrain_map: TerrainMap, path: str) -> None:
    """Save a top view of the map's heights with tile types and levels labelled (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    field = terrain_map.heightfield
    fig, ax = plt.subplots(figsize=(12, 7))
    extent = (-field.half_size_x, field.half_size_x, -field.half_size_y, field.half_size_y)
    image = ax.imshow(field.heights, origin="lower", extent=extent, cmap="terrain")
    fig.colorbar(image, ax=ax, label="height (m)", shrink=0.6)
    origins = terrain_map.tile_origins
    ax.set_yticks(origins[:, 0, 1], [f"{k}: {d:.1f}" for k, d in
                                     enumerate(terrain_map.difficulties)])
    ax.set_xticks(origins[0, :, 0], terrain_map.column_types, rotation=60, ha="right",
                  fontsize=7)
    ax.set_ylabel("level: difficulty")
    half = 0.5 * terrain_map.tile_size
    ax.set_ylim(origins[0, 0, 1] - half - 2, origins[-1, 0, 1] + half + 2)
    ax.set_xlim(origins[0, 0, 0] - half - 2, origins[0, -1, 0] + half + 2)
    ax.set_title("terrain map: rows = difficulty levels, columns = terrain types")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)

