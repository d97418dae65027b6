"""Pictures of the terrains: the curriculum map from above (matplotlib) and an Aliengo standing
on stairs (MuJoCo's renderer, EGL by default; set MUJOCO_GL=osmesa to use OSMesa).

    python tools/render_terrain.py                 # docs/terrain_map.png, docs/aliengo_on_stairs.png
    python tools/render_terrain.py --out-dir /tmp --stairs-difficulty 0.8
"""

from __future__ import annotations

import argparse
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402

from envs import AliengoConfig, AliengoEnv, terrain  # noqa: E402


def robot_on_stairs(difficulty: float, settle_s: float = 0.2) -> tuple[AliengoEnv, np.ndarray]:
    """Places the robot in the middle of a flight of stairs facing down it, pitched like the
    flight, its lowest foot 5 mm above a tread, and lets its feet land at zero action (its PD
    controller holding the nominal pose; no longer: without a policy it tips down the flight
    within about 0.6 s). Returns (env, qpos)."""
    env = AliengoEnv(AliengoConfig(terrain="stairs_down", terrain_difficulty=difficulty,
                                   randomise=False, obs_noise=0.0))
    state = jax.jit(env.reset_on_tile)(jax.random.PRNGKey(0), 1, 1)
    origin = np.asarray(env.tile_origins[1, 1])
    pitch = np.arctan(terrain.stair_step_height(difficulty) / terrain.STEP_WIDTH)  # nose down
    qpos = np.asarray(state.pipeline_state.qpos).copy()
    qpos[:7] = [origin[0] + 2.0, origin[1], origin[2], np.cos(pitch / 2), 0, np.sin(pitch / 2), 0]
    data = mujoco.MjData(env.mj_model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(env.mj_model, data)
    feet = data.geom_xpos[env.foot_geom_ids]
    ground = np.asarray(env.ground_height(jnp.asarray(feet[:, :2])))
    qpos[2] += np.max(ground - feet[:, 2]) + env.foot_radius + 0.005
    state = state.replace(pipeline_state=state.pipeline_state.replace(qpos=jnp.asarray(qpos)))
    step = jax.jit(env.step)
    for _ in range(int(settle_s / env.dt)):
        state = step(state, jnp.zeros(12))
    if float(state.info["fell"]):
        raise RuntimeError("the robot fell while settling on the stairs; try a lower difficulty")
    return env, np.asarray(state.pipeline_state.qpos)


def render(env: AliengoEnv, qpos: np.ndarray, path: str, width=960, height=640):
    model = env.mj_model
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_forward(model, data)
    camera = mujoco.MjvCamera()
    camera.lookat[:] = qpos[:3] - [0.0, 0.0, 0.1]
    camera.distance, camera.azimuth, camera.elevation = 1.8, 110.0, -15.0
    renderer = mujoco.Renderer(model, height, width)
    try:
        renderer.update_scene(data, camera)
        Image.fromarray(renderer.render()).save(path)
    finally:
        renderer.close()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out-dir", default="docs")
    parser.add_argument("--stairs-difficulty", type=float, default=0.5)
    args = parser.parse_args()
    os.makedirs(args.out_dir, exist_ok=True)

    map_path = os.path.join(args.out_dir, "terrain_map.png")
    terrain.plot_map(terrain.curriculum_map(), map_path)
    print(f"wrote {map_path}")

    env, qpos = robot_on_stairs(args.stairs_difficulty)
    image_path = os.path.join(args.out_dir, "aliengo_on_stairs.png")
    try:
        render(env, qpos, image_path)
    except Exception as error:  # no OpenGL backend: say so, keep the map
        print(f"could not render with MuJoCo (MUJOCO_GL={os.environ['MUJOCO_GL']}): {error}. "
              f"Install EGL or OSMesa, or try MUJOCO_GL=osmesa.", file=sys.stderr)
        return 1
    print(f"wrote {image_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
