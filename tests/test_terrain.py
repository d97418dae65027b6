"""Terrains: tile generators, the map layout, height lookup against MuJoCo's own surface and
contacts, robots on every tile, the curriculum rule and its use in the training wrapper."""

import types

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from brax.envs.base import State
from mujoco import mjx

import hinf_ppo_aliengo as hp
from envs import AliengoConfig, AliengoEnv, terrain
from envs.aliengo import privileged_slice
from envs.terrain import TerrainMapConfig

TILE, RES, PLATFORM = 8.0, 0.1, 3.0
MID = 40  # the centre vertex of an 81-vertex tile


# --------------------------------------------------------------------------------- generators


@pytest.mark.parametrize("up", [False, True])
def test_slope_gradient_is_0_4_times_difficulty(up):
    tile = terrain.slope_tile(0.5, up, TILE, RES, PLATFORM)
    assert tile.shape == (81, 81)
    line = tile[MID].astype(np.float64)  # through the centre, along x
    face = np.diff(line[:25]) / RES  # edge (x = 0) to the platform (edge distance 2.5 m)
    np.testing.assert_allclose(face, -0.2 if up else 0.2, atol=1e-5)  # gradient 0.4 x 0.5
    assert np.degrees(np.arctan(abs(face.mean()))) == pytest.approx(11.31, abs=0.01)
    np.testing.assert_allclose(tile[25:56, 25:56], (-1 if up else 1) * 0.2 * 2.5, atol=1e-5)
    assert np.all(tile[0] == 0) and np.all(tile[:, -1] == 0)  # borders at 0


def test_rough_slope_adds_bounded_noise():
    rng = np.random.default_rng(0)
    smooth = terrain.slope_tile(0.5, False, TILE, RES, PLATFORM)
    rough = terrain.rough_slope_tile(0.5, False, TILE, RES, PLATFORM, rng)
    noise = rough - smooth
    assert np.abs(noise).max() <= terrain.ROUGHNESS + 1e-6
    assert noise[:20].std() > 0.3 * terrain.ROUGHNESS  # really rough, not a rounding error
    np.testing.assert_array_equal(noise[25:56, 25:56], 0.0)  # but the platform is flat


@pytest.mark.parametrize("difficulty", [0.0, 0.5, 1.0])
def test_stairs_step_height_and_tread_width(difficulty):
    step = 0.05 + 0.18 * difficulty
    tile = terrain.stairs_tile(difficulty, False, TILE, RES, PLATFORM)
    line = tile[MID, :MID + 1].astype(np.float64)  # edge -> centre, climbing
    rises = np.diff(line)
    np.testing.assert_allclose(rises[rises > 1e-6], step, atol=1e-5)
    # treads of 0.3 m (3 cells) from the edge up to the platform, 8 steps up in all
    edges = np.flatnonzero(rises > 1e-6) + 1
    np.testing.assert_allclose(np.diff(edges) * RES, 0.3, atol=1e-6)
    assert len(edges) == 8 and line[-1] == pytest.approx(8 * step, abs=1e-5)
    up = terrain.stairs_tile(difficulty, True, TILE, RES, PLATFORM)
    np.testing.assert_allclose(up, -tile)  # "up" tiles are the same stairs, sunk: a pit


def test_discrete_blocks_stay_within_their_height_range():
    difficulty = 0.7
    top = 0.05 + 0.2 * difficulty
    tile = terrain.discrete_tile(difficulty, TILE, RES, PLATFORM, np.random.default_rng(3))
    assert np.abs(tile).max() <= top + 1e-6
    assert np.abs(tile).max() > 0.5 * top  # blocks are there
    assert len(np.unique(np.round(tile, 5))) > 10  # of many heights
    np.testing.assert_array_equal(tile[26:55, 26:55], 0.0)  # the flat central platform


def test_map_layout():
    config = TerrainMapConfig()
    tmap = terrain.curriculum_map(config)
    field = tmap.heightfield
    assert field.heights.shape == (10 * 80 + 2 * 200 + 1, 20 * 80 + 2 * 200 + 1)
    assert tmap.tile_origins.shape == (10, 20, 3)
    np.testing.assert_allclose(tmap.difficulties, np.arange(10) / 10)
    kinds = tmap.column_types
    counts = {kind: kinds.count(kind) for kind in set(kinds)}
    assert counts == {"slope_up": 1, "slope_down": 1, "rough_slope_up": 1,
                      "rough_slope_down": 1, "stairs_up": 7, "stairs_down": 5, "discrete": 4}
    # tiles 8 m apart: levels along y, columns along x
    np.testing.assert_allclose(np.diff(tmap.tile_origins[:, 0, 1]), 8.0, atol=1e-4)
    np.testing.assert_allclose(np.diff(tmap.tile_origins[0, :, 0]), 8.0, atol=1e-4)
    # a stairs tile at level 6 is exactly the generator's tile, at its place in the map
    j = kinds.index("stairs_down")
    expected = terrain.stairs_tile(0.6, False, TILE, RES, PLATFORM)
    r, c = 200 + 6 * 80, 200 + j * 80
    np.testing.assert_array_equal(field.heights[r:r + 81, c:c + 81], expected)
    # the origins sit on their tile's platform
    ground = terrain.ground_height(jnp.asarray(field.heights), field.half_size_x,
                                   field.half_size_y, jnp.asarray(tmap.tile_origins[..., :2]))
    np.testing.assert_allclose(ground, tmap.tile_origins[..., 2], atol=1e-5)
    # the border is flat
    assert np.all(field.heights[:200] == 0) and np.all(field.heights[:, -200:] == 0)


def test_single_type_map_is_one_type_at_one_difficulty():
    tmap = terrain.make_map("stairs_up", 0.3)
    assert set(tmap.column_types) == {"stairs_up"} and not tmap.curriculum
    np.testing.assert_allclose(tmap.difficulties, 0.3)
    assert tmap.heightfield.heights.min() == pytest.approx(-8 * (0.05 + 0.18 * 0.3), abs=1e-5)


def test_bad_map_configs_name_the_field():
    with pytest.raises(ValueError, match="max_init_level"):
        TerrainMapConfig(num_levels=4, max_init_level=4)
    with pytest.raises(ValueError, match="proportions"):
        TerrainMapConfig(proportions=(("lava", 1.0),))
    with pytest.raises(ValueError, match="tile_size"):
        TerrainMapConfig(tile_size=8.05)


# ------------------------------------------------------------- heights agree with MuJoCo's


@pytest.fixture(scope="module")
def curriculum_env():
    return AliengoEnv(AliengoConfig(terrain="curriculum", randomise=False, obs_noise=0.0))


def test_ground_height_matches_mujoco_ray_casts_on_the_map(curriculum_env):
    """The model's hfield (rescaled by MuJoCo to [0, 1], offset) reproduces the map's metres,
    and ground_height reads MuJoCo's triangulated surface."""
    env = curriculum_env
    m = env.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    rng = np.random.default_rng(0)
    origins = env.terrain_map.tile_origins.reshape(-1, 3)
    xy = origins[rng.integers(0, len(origins), 300), :2] + rng.uniform(-4, 4, (300, 2))
    mujoco_z = []
    for x, y in xy:
        start = np.array([x, y, 5.0])
        distance = mujoco.mj_rayHfield(m, d, env.floor_geom_id, start, np.array([0, 0, -1.0]))
        mujoco_z.append(5.0 - distance)
    ours = np.asarray(env.ground_height(jnp.asarray(xy, jnp.float32)))
    np.testing.assert_allclose(ours, mujoco_z, atol=2e-4)
    # and the triangulation matters: bilinear interpolation would be off on rough tiles
    assert np.ptp(env.heightfield.heights) > 1.0


def sphere_on_a_rail_model(heightfield: terrain.HeightField, radius: float) -> mujoco.MjModel:
    """A sphere that can only move vertically, over the hfield, with the Aliengo scene's
    solver settings (its contacts are the ones the robot's feet get)."""
    elevation, size_z, z_offset, base_depth = terrain.hfield_model_data(heightfield)
    spec = mujoco.MjSpec()
    spec.option.timestep = 0.005
    spec.option.iterations, spec.option.ls_iterations = 4, 8
    spec.option.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    hfield = spec.add_hfield(name="terrain", nrow=heightfield.nrow, ncol=heightfield.ncol,
                             size=[heightfield.half_size_x, heightfield.half_size_y, size_z,
                                   base_depth])
    hfield.userdata = elevation.ravel().tolist()
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_HFIELD, hfieldname="terrain",
                            pos=[0, 0, z_offset])
    ball = spec.worldbody.add_body(name="ball")
    ball.add_joint(type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 0, 1])
    ball.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[radius, 0, 0], mass=1.0)
    return spec.compile()


def test_a_sphere_dropped_in_mjx_rests_at_the_sampled_height_plus_its_radius():
    config = TerrainMapConfig(border=1.0)
    tmap = terrain.build_map(np.array([0.8]), ("stairs_down", "slope_down", "rough_slope_up"),
                             config, curriculum=False)
    field = tmap.heightfield
    radius = 0.03
    origins = tmap.tile_origins[0]  # (3, 3): stairs, slope, rough slope centres
    points, slopes = [], []
    for k in range(4):  # the middle of the 2nd..5th treads from the edge (0.3 m treads)
        points.append(origins[0, :2] + [-4.0 + 0.3 * (k + 1) + 0.15, 0.0])
        slopes.append(0.0)
    points.append(origins[0, :2])  # the stairs' platform
    slopes.append(0.0)
    for offset in (-3.0, -2.2, 2.6):  # on the smooth slope's west and east faces
        points.append(origins[1, :2] + [offset, 0.0])
        slopes.append(0.4 * 0.8)
    rng = np.random.default_rng(1)
    for _ in range(4):  # anywhere on the rough slope (the contact point is not below centre)
        points.append(origins[2, :2] + rng.uniform(-3.5, 3.5, 2))
        slopes.append(np.nan)
    points = np.array(points, np.float32)
    ground = np.asarray(terrain.ground_height(
        jnp.asarray(field.heights), field.half_size_x, field.half_size_y, jnp.asarray(points)))

    model = sphere_on_a_rail_model(field, radius)
    mx = mjx.put_model(model)

    def settle(xy, start_z):
        model_at = mx.replace(body_pos=mx.body_pos.at[1].set(jnp.array([xy[0], xy[1], 0.0])))
        data = mjx.make_data(model_at).replace(qpos=jnp.array([start_z]))
        data = jax.lax.fori_loop(0, 300, lambda _, d: mjx.step(model_at, d), data)
        return data.qpos[0]

    rest = np.asarray(jax.jit(jax.vmap(settle))(jnp.asarray(points),
                                                jnp.asarray(ground + radius + 0.05)))
    flat = ~np.isnan(slopes) & (np.array(slopes) == 0)
    planar = ~np.isnan(slopes) & (np.array(slopes) > 0)
    # resting on a plane of gradient g, the centre is r sqrt(1 + g^2) above the surface point
    # under it; contacts are soft (a few mm of penetration under 1 g)
    np.testing.assert_allclose(rest[flat], ground[flat] + radius, atol=4e-3)
    expected = ground[planar] + radius * np.sqrt(1 + np.array(slopes)[planar] ** 2)
    np.testing.assert_allclose(rest[planar], expected, atol=4e-3)
    rough = np.isnan(slopes)
    assert np.all(rest[rough] > ground[rough] + radius - 4e-3)  # never sunk
    assert np.all(rest[rough] < ground[rough] + radius + 0.02)  # and resting, not floating


# ------------------------------------------------------------------- robots on every tile


@pytest.fixture(scope="module")
def every_tile(curriculum_env):
    """One robot spawned at the centre of each of the map's 200 tiles, level-major."""
    tmap = curriculum_env.terrain_map
    levels, columns = np.meshgrid(np.arange(tmap.num_levels), np.arange(tmap.num_columns),
                                  indexing="ij")
    levels, columns = jnp.asarray(levels.ravel()), jnp.asarray(columns.ravel())
    keys = jax.random.split(jax.random.PRNGKey(0), levels.shape[0])
    return levels, columns, jax.jit(jax.vmap(curriculum_env.reset_on_tile))(keys, levels, columns)


def test_a_robot_spawned_on_every_tile_stands_for_two_seconds(curriculum_env, every_tile):
    env = curriculum_env
    tmap = env.terrain_map
    levels, columns, state = every_tile
    n = levels.shape[0]

    # spawned at the tile's centre, the lowest foot 5 mm above the surface
    origins = env.tile_origins[levels, columns]
    np.testing.assert_allclose(state.pipeline_state.qpos[:, :2], origins[:, :2], atol=1e-5)
    feet = state.pipeline_state.geom_xpos[:, env.foot_geom_ids]  # (n, 4, 3)
    clearance = feet[..., 2] - jax.vmap(env.ground_height)(feet[..., :2]) - env.foot_radius
    np.testing.assert_allclose(clearance.min(axis=1), 0.005, atol=1e-4)
    # the height samples show the tile's shape: ground under the base - ground at the sample
    samples = np.asarray(state.obs["privileged_state"][:, privileged_slice("height_samples")])
    assert samples.shape == (n, 187)
    stairs = tmap.column_types.index("stairs_down")
    on_stairs = 9 * tmap.num_columns + stairs  # level 9: 0.212 m steps, 1.45 m up
    # the 1.6 x 1.0 m grid (any yaw) fits on the 3 m platform, 8 steps above the tile's edge
    np.testing.assert_allclose(samples[on_stairs], 0.0, atol=1e-4)
    assert float(origins[on_stairs, 2]) == pytest.approx(8 * (0.05 + 0.18 * 0.9), abs=1e-5)
    # moved 2.5 m along +x onto a level-9 slope_down face (gradient 0.4 x 0.9, falling
    # outwards), facing +x: a sample dx ahead sees the ground 0.36 dx lower
    on_slope = 9 * tmap.num_columns + tmap.column_types.index("slope_down")
    data = jax.tree.map(lambda x: x[on_slope], state.pipeline_state)
    data = data.replace(qpos=data.qpos.at[:2].set(origins[on_slope, :2] + jnp.array([2.5, 0.0])))
    on_face = env._height_samples(data, jnp.eye(3))
    np.testing.assert_allclose(on_face, 0.36 * terrain.HEIGHT_SAMPLE_POINTS[:, 0], atol=1e-3)
    assert float(jnp.max(on_face)) == pytest.approx(0.36 * 0.8, abs=1e-3)

    def stand(state, _):
        state = jax.vmap(env.step)(state, jnp.zeros((n, 12)))
        data = state.pipeline_state
        feet = data.geom_xpos[:, env.foot_geom_ids]
        clearance = feet[..., 2] - jax.vmap(env.ground_height)(feet[..., :2]) - env.foot_radius
        height = data.qpos[:, 2] - jax.vmap(env.ground_height)(data.qpos[:, :2])
        return state, (state.done, clearance.min(axis=1), height)

    state, (done, clearance, height) = jax.jit(
        lambda s: jax.lax.scan(stand, s, None, length=100))(state)
    assert float(done.max()) == 0.0  # no fall (nor time-out) anywhere
    assert float(clearance.min()) > -0.01  # no foot sinks into the ground
    np.testing.assert_allclose(height[-1], env.config.base_height_target, atol=0.02)


# ------------------------------------------------------------------------------ curriculum


def test_curriculum_move_on_constructed_distances():
    distance = jnp.array([4.5, 3.9, 1.0, 9.0, 2.0, 0.0])
    command = jnp.array([20.0, 6.0, 20.0, 1.0, 3.0, 0.0])  # commanded distance, m
    np.testing.assert_array_equal(terrain.curriculum_move(distance, command, 8.0),
                                  [1, 0, -1, 1, 0, 0])


def test_next_level_moves_clamps_and_wraps():
    rng = jax.random.PRNGKey(0)
    level = jnp.array([3, 3, 3, 0, 9])
    move = jnp.array([1, -1, 0, -1, 0])
    np.testing.assert_array_equal(terrain.next_level(level, move, 10, rng), [4, 2, 3, 0, 9])
    cleared = terrain.next_level(jnp.full(2000, 9), jnp.ones(2000, jnp.int32), 10, rng)
    assert cleared.min() >= 0 and cleared.max() <= 9  # a random level, across the range
    assert len(np.unique(np.asarray(cleared))) == 10


def test_env_curriculum_move_reads_the_distance_from_the_tile_centre(curriculum_env,
                                                                    every_tile):
    env = curriculum_env
    state = jax.tree.map(lambda x: x[2 * 20 + 5], every_tile[2])  # level 2, column 5
    origin = env.tile_origins[2, 5]

    def moved(dx, speed):
        qpos = state.pipeline_state.qpos.at[0].set(origin[0] + dx)
        info = dict(state.info, command=jnp.array([speed, 0.0, 0.0]))
        return int(env.curriculum_move(state.replace(
            pipeline_state=state.pipeline_state.replace(qpos=qpos), info=info)))

    assert moved(4.2, 1.0) == 1  # more than half a tile
    assert moved(3.0, 1.0) == -1  # less than half of the 20 m it was asked to walk
    assert moved(3.0, 0.2) == 0  # asked for 4 m, walked 3


class TrackEnv:
    """A physics-free stand-in with the curriculum interface: the state is a robot's x, it
    moves by the action's first entry each step, and every episode lasts three steps."""

    curriculum = True
    terrain_map = types.SimpleNamespace(num_levels=10)

    def reset_on_tile(self, rng, level, column):
        return State(pipeline_state=jnp.zeros(1), obs={}, reward=jnp.float32(0.0),
                     done=jnp.float32(0.0), metrics={},
                     info={"terrain_level": jnp.int32(level), "terrain_column": column,
                           "episode_step": jnp.int32(0), "disturbance": jnp.zeros(3)})

    def step(self, state, action):
        step = state.info["episode_step"] + 1
        info = dict(state.info, episode_step=step)
        return state.replace(pipeline_state=state.pipeline_state + action[:1],
                             done=(step >= 3).astype(jnp.float32), info=info)

    def curriculum_move(self, state):
        return terrain.curriculum_move(jnp.abs(state.pipeline_state[0]), jnp.float32(4.0), 8.0)

    # what is tested: the Aliengo env's reset pool and its pick, on this env's physics
    CURRICULUM_MOVES = AliengoEnv.CURRICULUM_MOVES
    reset_pool = AliengoEnv.reset_pool
    restart_states = AliengoEnv.restart_states


def test_the_reset_pool_restarts_each_robot_on_the_level_its_episode_earned():
    """AliengoEnv.reset_pool draws each robot's fresh state one level down, on its level and
    one up; restart_states picks the one its finished episode earned (the training scripts'
    BatchedEnv swaps it in)."""
    env = TrackEnv()
    batched = hp.BatchedEnv(env, 4)
    levels = jnp.array([0, 5, 5, 9])
    state = jax.vmap(env.reset_on_tile)(jax.random.split(jax.random.PRNGKey(0), 4), levels,
                                        jnp.arange(4))
    fresh = env.reset_pool(state, jax.random.PRNGKey(1))
    np.testing.assert_array_equal(fresh.info["terrain_level"][:, :3],
                                  [[0, 4, 4], [0, 5, 5], [1, 6, 6]])
    assert 0 <= int(fresh.info["terrain_level"][2, 3]) <= 9  # cleared the top: random level
    # walk 3 steps: robot 0 walks 1.5 m per step (4.5 m: up), 1 walks 0.1 (0.3 m < 2 m: down),
    # 2 walks 1.0 (3 m: stays), 3 walks 2.0 (6 m from the top level: a random level)
    speeds = jnp.array([1.5, 0.1, 1.0, 2.0])
    action = jnp.stack([speeds, jnp.zeros(4)], axis=1)
    for _ in range(3):
        finished = batched.step(state, action, jnp.zeros((4, 3)))
        state = hp.tree_where(finished.done > 0, env.restart_states(finished, fresh), finished)
    np.testing.assert_array_equal(finished.done, 1.0)
    np.testing.assert_array_equal(state.info["terrain_level"][:3], [1, 4, 5])
    assert int(state.info["terrain_level"][3]) == int(fresh.info["terrain_level"][2, 3])
    np.testing.assert_array_equal(state.info["terrain_column"], [0, 1, 2, 3])  # type is kept
    np.testing.assert_array_equal(state.info["episode_step"], 0)  # they were all reset
