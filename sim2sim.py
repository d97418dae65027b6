"""Sim-to-sim: run an exported Aliengo policy in native MuJoCo with full contacts.

Training uses MJX with only the feet colliding, 5 ms physics steps and 4 Newton iterations.
Here the exported policy (export_policy.py: policy.npz + policy.json, run with NumPy by
deploy/numpy_policy.py, as on the robot) drives `mujoco.MjData` on the CPU: every robot geom
collides with the floor, the physics step is smaller (2 ms by default), MuJoCo's default
solver settings, and the PD loop runs at the physics rate like a robot's low-level controller
at the policy's 50 Hz targets. The command is vx = 1.0 m/s; the forces are evaluate.py's
protocols (none, continuous, sudden). It reports the same tracking metrics as evaluate.py and
whether the robot fell.

    python export_policy.py runs/NAME/policy.npz
    python sim2sim.py runs/NAME/export --protocol sudden --terrain stairs_up --difficulty 0.3
    python sim2sim.py runs/NAME/export --video sim2sim.mp4      # where rendering works
    python sim2sim.py runs/NAME/export --viewer                  # with a display
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import types

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

import evaluate
from deploy.numpy_policy import NumpyPolicy
from envs import aliengo, legged, terrain

PROTOCOLS = ("none", "continuous", "sudden")
COMMAND = np.array([1.0, 0.0, 0.0])  # vx, vy, yaw rate: the paper's test command


def full_contact_model(terrain_name: str, difficulty: float, physics_dt: float) -> mujoco.MjModel:
    """The training scene on the same floor, with every robot geom colliding with the floor
    (trunk, hips, thighs, calves, feet; no self-collisions) and MuJoCo's default solver."""
    config = aliengo.AliengoConfig(terrain=terrain_name, terrain_difficulty=difficulty)
    terrain_map = terrain.make_map(config.terrain, config.terrain_difficulty, config.terrain_map)
    model = legged.load_scene(aliengo.SCENE_XML, terrain_map.heightfield, physics_dt)
    floor = model.geom("floor").id
    robot = np.arange(model.ngeom) != floor
    model.geom_contype[robot] = 0  # robot geoms never collide with each other...
    model.geom_conaffinity[robot] = 1  # ...but all of them with the floor (contype 1)
    model.opt.iterations, model.opt.ls_iterations = 100, 50
    return model, terrain_map


def proprio_frame(data: mujoco.MjData, command, last_action, default_joint_pos) -> np.ndarray:
    """(45,) the observation frame of policy.json, from MjData as a robot's sensors give it:
    MuJoCo's free-joint angular velocity is in the base frame (the IMU's gyro), gravity is
    rotated into the base frame (the IMU's orientation estimate)."""
    rot = data.xmat[1].reshape(3, 3)  # the trunk, body 1: base -> world
    kin = {"ang_vel": data.qvel[3:6], "gravity": rot.T @ np.array([0.0, 0.0, -1.0]),
           "q": data.qpos[7:19], "qd": data.qvel[6:18]}
    return np.asarray(legged.proprio_frame(kin, command, last_action, default_joint_pos),
                      np.float64)


def fell(data, floor: int, allowed: set, ground_height) -> bool:
    """The training env's fall, from MjData: a robot geom other than the `allowed` ones (feet,
    calves) touching the floor, |roll| > 0.8, |pitch| > 1.0 or the base below 0.15 m over the
    ground."""
    for contact in data.contact[:data.ncon]:
        other = contact.geom2 if contact.geom1 == floor else contact.geom1
        if floor in (contact.geom1, contact.geom2) and other not in allowed:
            return True
    rot = data.xmat[1].reshape(3, 3)
    roll, pitch = np.arctan2(rot[2, 1], rot[2, 2]), np.arcsin(np.clip(-rot[2, 0], -1, 1))
    height = data.qpos[2] - ground_height(data.qpos[:2])
    return bool(abs(roll) > 0.8 or abs(pitch) > 1.0 or height < 0.15)


def run(export_dir: str, protocol: str = "none", terrain_name: str = "flat",
        difficulty: float = 0.5, seconds: float = 20.0, physics_dt: float = 0.002,
        seed: int = 0, open_viewer=None) -> dict:
    """One episode. Returns metrics plus the per-step records (vx, force, qpos).
    open_viewer(model, data), if given, returns a viewer synced after every control step."""
    policy = NumpyPolicy(os.path.join(export_dir, "policy.npz"),
                         os.path.join(export_dir, "policy.json"))
    manifest = policy.manifest
    if manifest["robot"] != "aliengo":
        raise ValueError(f"sim2sim runs Aliengo policies; this one is for {manifest['robot']}")
    model, terrain_map = full_contact_model(terrain_name, difficulty, physics_dt)
    field = terrain_map.heightfield
    heights = jnp.asarray(field.heights)

    def ground_height(xy):
        return float(terrain.ground_height(heights, field.half_size_x, field.half_size_y,
                                           jnp.asarray(xy, jnp.float32)))

    control_dt = manifest["control_dt"]
    substeps = int(round(control_dt / physics_dt))
    kp, kd = manifest["pd"]["kp"], manifest["pd"]["kd"]
    torque_limit = model.actuator_ctrlrange[:, 1]
    default_joint_pos = np.asarray(manifest["default_joint_pos"])
    history_length = manifest["observation"]["history_length"]

    # Start at the first tile's centre, standing in the nominal pose, feet 5 mm up.
    data = mujoco.MjData(model)
    data.qpos[:3] = terrain_map.tile_origins[0, 0]
    data.qpos[3:7] = (1.0, 0.0, 0.0, 0.0)
    data.qpos[7:19] = default_joint_pos
    mujoco.mj_kinematics(model, data)
    feet = np.array([data.geom_xpos[model.geom(f"{leg}_foot").id] for leg in aliengo.LEGS])
    radius = model.geom_size[model.geom("FR_foot").id, 0]
    data.qpos[2] += max(ground_height(f[:2]) - f[2] for f in feet) + radius + 0.005
    mujoco.mj_forward(model, data)

    force_fn = {"none": evaluate.no_force, "continuous": evaluate.continuous_force,
                "sudden": evaluate.sudden_force}[protocol]
    force_fn = jax.jit(force_fn)
    rngs = jax.random.split(jax.random.PRNGKey(seed), 1)
    trunk = model.body("trunk").id
    floor = model.geom("floor").id
    allowed = {model.geom(f"{leg}_{part}").id for leg in aliengo.LEGS for part in ("foot", "calf")}

    viewer = None if open_viewer is None else open_viewer(model, data)
    last_action = np.zeros(12)
    frame = proprio_frame(data, COMMAND, last_action, default_joint_pos)
    history = np.tile(frame, (history_length, 1))
    steps = int(round(seconds / control_dt))
    records = {"vx": [], "force": [], "qpos": []}
    fall_step = None
    for step in range(steps):
        action = np.clip(policy.act(history.reshape(-1)), -policy.action_clip, policy.action_clip)
        q_target = default_joint_pos + policy.action_scale * action
        force = np.asarray(force_fn(step, rngs))[0]
        data.xfrc_applied[trunk, :3] = force
        for _ in range(substeps):  # the robot's low-level PD loop
            tau = kp * (q_target - data.qpos[7:19]) - kd * data.qvel[6:18]
            data.ctrl[:] = np.clip(tau, -torque_limit, torque_limit)
            mujoco.mj_step(model, data)
        if viewer is not None:
            viewer.sync()
        rot = data.xmat[trunk].reshape(3, 3)
        records["vx"].append(float((rot.T @ data.qvel[:3])[0]))
        records["force"].append(force)
        records["qpos"].append(data.qpos.copy())
        if fell(data, floor, allowed, ground_height):
            fall_step = step
            break
        last_action = action
        frame = proprio_frame(data, COMMAND, last_action, default_joint_pos)
        history = np.concatenate([history[1:], frame[None]])

    if viewer is not None:
        viewer.close()
    vx = np.array(records["vx"] + [0.0] * (steps - len(records["vx"])))  # 0 after a fall
    return {
        "protocol": protocol, "terrain": terrain_name, "difficulty": difficulty,
        "physics_dt": physics_dt, "seconds": seconds, "seed": seed,
        "fell": fall_step is not None,
        "time_to_fall_s": None if fall_step is None else (fall_step + 1) * control_dt,
        "mean_vx": float(vx.mean()), "tracking_error": float(np.abs(vx - COMMAND[0]).mean()),
        "records": {k: np.asarray(v) for k, v in records.items()},
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("export_dir", help="folder with export_policy.py's policy.npz and .json")
    parser.add_argument("--protocol", default="none", choices=PROTOCOLS)
    parser.add_argument("--terrain", default="flat", help="flat or a tile type, e.g. stairs_up")
    parser.add_argument("--difficulty", type=float, default=0.5)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--physics-dt", type=float, default=0.002, help="s; must divide 0.02")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="metrics JSON (default: export_dir/sim2sim.json)")
    parser.add_argument("--video", default=None, help="MP4 path, where OpenGL rendering works")
    parser.add_argument("--viewer", action="store_true", help="live mujoco.viewer (a display)")
    args = parser.parse_args(argv)
    for name in ("policy.npz", "policy.json"):
        if not os.path.isfile(os.path.join(args.export_dir, name)):
            print(f"error: no {name} in {args.export_dir} (run export_policy.py first)",
                  file=sys.stderr)
            return 2
    if args.terrain not in ("flat",) + terrain.TILE_TYPES:
        print(f"error: --terrain: choose flat or one of {', '.join(terrain.TILE_TYPES)}",
              file=sys.stderr)
        return 2
    steps = 0.02 / args.physics_dt
    if args.physics_dt <= 0 or abs(steps - round(steps)) > 1e-6:
        print("error: --physics-dt must divide the 0.02 s control period", file=sys.stderr)
        return 2
    open_viewer = None
    if args.viewer:
        if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            print("error: --viewer needs a display (none here); use --video instead",
                  file=sys.stderr)
            return 2
        import mujoco.viewer

        open_viewer = mujoco.viewer.launch_passive
    try:
        result = run(args.export_dir, args.protocol, args.terrain, args.difficulty,
                     args.seconds, args.physics_dt, args.seed, open_viewer)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    records = result.pop("records")
    out = args.out or os.path.join(args.export_dir, "sim2sim.json")
    with open(out, "w") as f:
        json.dump(result, f, indent=2)
    print(f"{args.protocol} on {args.terrain}: mean vx {result['mean_vx']:.2f} m/s, tracking "
          f"error {result['tracking_error']:.2f} m/s, "
          f"{'fell at %.2f s' % result['time_to_fall_s'] if result['fell'] else 'no fall'}; "
          f"wrote {out}")
    if args.video:
        model, _ = full_contact_model(args.terrain, args.difficulty, args.physics_dt)
        env = types.SimpleNamespace(mj_model=model, trunk_body_id=model.body("trunk").id)
        try:
            evaluate.render_video(env, records["qpos"], records["force"], args.video, 0.02)
            print(f"wrote {args.video}")
        except RuntimeError as error:
            print(f"no video: {error}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
