"""Sim-to-sim: run an exported policy (Aliengo or A1 biped) in native MuJoCo with full contacts.

Training uses MJX with only the feet colliding, 5 ms physics steps and 4 Newton iterations.
Here the exported policy (export_policy.py: policy.npz + policy.json, run with NumPy by
deploy/numpy_policy.py, as on the robot) drives `mujoco.MjData` on the CPU: every robot geom
collides with the floor, the physics step is smaller (2 ms by default), MuJoCo's default
solver settings, and the PD loop runs at the physics rate like a robot's low-level controller
at the policy's 50 Hz targets. The manifest's "robot" picks the scene, spawn, gains and the
env's bookkeeping, each read from MjData with the env's own functions:

  aliengo   command vx = 1.0 m/s (--command), evaluate.py's none, continuous or sudden
            forces, on flat ground or a tile type; the episode ends at a fall.
  a1_biped  command 0 (--command; it is to stand up on its hind legs), evaluate.py's none or
            biped-impulse forces (--axis x or y of the heading frame), flat ground only; the
            episode runs on after a fall (terminate_on_fall=False), every fall is counted.

It reports evaluate.py's per-episode metrics (forward velocity and tracking error, falls, task
reward and cost; the biped also the time stood up and r_ori).

    python export_policy.py runs/NAME/policy.npz
    python sim2sim.py runs/NAME/export --protocol sudden --terrain stairs_up --difficulty 0.3
    python sim2sim.py runs/BIPED/export --protocol biped-impulse --axis y
    python sim2sim.py runs/NAME/export --video sim2sim.mp4      # where rendering works
    python sim2sim.py runs/NAME/export --viewer                  # with a display
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import sys
import time
import types
from typing import Annotated, Optional

import tyro

import run_utils
from deploy.numpy_policy import NumpyPolicy  # NumPy only

# evaluate.py's protocols for each robot (less the attack, which needs a trained attacker and
# the privileged observation) and its commands (vx, vy, yaw rate): the paper's test command for
# the Aliengo, standing still on the hind legs for the biped.
PROTOCOLS = {"aliengo": ("none", "continuous", "sudden"), "a1_biped": ("none", "biped-impulse")}
DEFAULT_COMMAND = {"aliengo": (1.0, 0.0, 0.0), "a1_biped": (0.0, 0.0, 0.0)}
AXES = ("x", "y")  # biped-impulse: along the heading frame's x or y


@dataclasses.dataclass
class Args:
    export_dir: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="EXPORT_DIR")]
    """folder with export_policy.py's policy.npz and policy.json"""
    protocol: str = "none"
    """aliengo: none, continuous, sudden; a1_biped: none, biped-impulse"""
    axis: str = "x"
    """biped-impulse: push along the heading frame's x or y"""
    command: Optional[tuple[float, float, float]] = None
    """VX VY YAW_RATE, m/s, m/s, rad/s; default 1 0 0 (aliengo), 0 0 0 (a1_biped)"""
    terrain: str = "flat"
    """flat or a tile type, e.g. stairs_up (a1_biped: flat only)"""
    difficulty: float = 0.5
    """terrain difficulty in [0, 1]"""
    seconds: float = 20.0
    """episode length, s (at least one 0.02 s control step)"""
    physics_dt: float = 0.002
    """physics step, s; must divide the 0.02 s control period"""
    seed: int = 0
    """seed of the force schedule"""
    out: Optional[str] = None
    """metrics JSON, missing folders created; default one file per run in EXPORT_DIR,
    sim2sim__{protocol}__{terrain}__seed{seed}__{time}.json"""
    video: Optional[str] = None
    """MP4 path, where OpenGL rendering works"""
    viewer: bool = False
    """live mujoco.viewer (needs a display)"""


UserError = run_utils.UserError  # a bad flag or file: one line, exit code 2, no traceback


def check_robot(manifest: dict, protocol: str, terrain_name: str) -> None:
    """ValueError (one line) for a protocol or terrain the policy's robot does not run."""
    robot = manifest["robot"]
    if robot not in PROTOCOLS:
        raise ValueError(f"sim2sim runs aliengo and a1_biped policies; this one is for {robot}")
    if protocol not in PROTOCOLS[robot]:
        raise ValueError(f"--protocol: {protocol} does not apply to the {robot} policy; "
                         f"choose one of {', '.join(PROTOCOLS[robot])}")
    if robot == "a1_biped" and terrain_name != "flat":
        raise ValueError(f"--terrain: the A1 biped runs on flat ground only, got {terrain_name}")


def out_path(args: Args) -> str:
    """--out, by default one file per run in the export folder (a second run keeps the first's):
    sim2sim__{protocol}__{terrain}__seed{seed}__{time}.json, the time fixed at the first call."""
    if args.out is None:
        args.out = os.path.join(args.export_dir, f"sim2sim__{args.protocol}__{args.terrain}__"
                                f"seed{args.seed}__{time.strftime('%Y%m%d-%H%M%S')}.json")
    return args.out


def validate(args: Args) -> NumpyPolicy:
    """Every flag and the exported files, before any simulation: the policy, or UserError.
    The flags are checked before the heavy imports (about 2 s), names and files after them."""
    protocols = tuple(dict.fromkeys(p for ps in PROTOCOLS.values() for p in ps))
    if args.protocol not in protocols:
        raise UserError(f"--protocol: unknown protocol {args.protocol!r}; choose one of "
                        f"{', '.join(protocols)}")
    if args.axis not in AXES:
        raise UserError(f"--axis: must be one of {', '.join(AXES)}, got {args.axis!r}")
    if args.command is not None and not all(math.isfinite(c) for c in args.command):
        raise UserError(f"--command: VX VY YAW_RATE must be finite, got "
                        f"{' '.join(str(c) for c in args.command)}")
    if not 0.0 <= args.difficulty <= 1.0:
        raise UserError(f"--difficulty: must be in [0, 1], got {args.difficulty}")
    if not 0.02 <= args.seconds < math.inf:
        raise UserError(f"--seconds: must be finite and at least one control step (0.02 s), "
                        f"got {args.seconds}")
    if not (0.0 < args.physics_dt <= 0.02
            and abs(0.02 / args.physics_dt - round(0.02 / args.physics_dt)) < 1e-6):
        raise UserError(f"--physics-dt: must divide the 0.02 s control period, got "
                        f"{args.physics_dt}")
    run_utils.check_seed(args.seed)
    if not os.path.isdir(args.export_dir):
        raise UserError(f"{args.export_dir} is not a folder (run export_policy.py first)")
    for name in ("policy.npz", "policy.json"):
        if not os.path.isfile(os.path.join(args.export_dir, name)):
            raise UserError(f"no {name} in {args.export_dir} (run export_policy.py first)")
    import evaluate  # the heavy imports, for the names and files below
    from envs import terrain

    if args.terrain not in ("flat",) + terrain.TILE_TYPES:
        raise UserError(f"--terrain: choose flat or one of {', '.join(terrain.TILE_TYPES)}")
    for flag, path in (("--out", out_path(args)), ("--video", args.video)):
        problem = None if path is None else evaluate.output_problem(path, folder=False)
        if problem:
            raise UserError(f"{flag}: {problem}")
    if args.viewer and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise UserError("--viewer needs a display (none here); use --video instead")
    try:
        policy = NumpyPolicy(os.path.join(args.export_dir, "policy.npz"),
                             os.path.join(args.export_dir, "policy.json"))
        check_robot(policy.manifest, args.protocol, args.terrain)
    except ValueError as error:  # ExportFileError included
        raise UserError(str(error)) from None
    if args.command is not None:  # the ranges the policy was trained on, as evaluate.py checks
        from envs import A1BipedConfig, AliengoConfig
        config = AliengoConfig() if policy.manifest["robot"] == "aliengo" else A1BipedConfig()
        run_utils.check_command(args.command, config, "--command")
    return policy


def parse(argv=None) -> Args:
    return run_utils.parse_flags(Args, argv, description=run_utils.description(__doc__))


if __name__ == "__main__":  # a mistake is refused before the heavy imports below (seconds)
    ARGS = parse()
    try:
        validate(ARGS)
    except UserError as error:
        print(f"error: {error}", file=sys.stderr)
        sys.exit(2)

# Heavy imports after the checks.
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

import evaluate  # noqa: E402
from envs import a1_biped, aliengo, legged, rewards, terrain  # noqa: E402

MODULES = {"aliengo": aliengo, "a1_biped": a1_biped}


def full_contact_model(robot: str, terrain_name: str = "flat", difficulty: float = 0.5,
                       physics_dt: float = 0.002):
    """The robot's training scene on its floor, with every robot geom colliding with the floor
    (trunk, hips, thighs, calves, feet; no self-collisions) and MuJoCo's default solver.
    Returns (model, heightfield, spawn point (3,)): the Aliengo at the first tile's centre,
    the biped at the origin of its flat floor, as A1BipedEnv.reset."""
    if robot == "aliengo":
        config = aliengo.AliengoConfig(terrain=terrain_name, terrain_difficulty=difficulty)
        terrain_map = terrain.make_map(config.terrain, config.terrain_difficulty,
                                       config.terrain_map)
        heightfield, origin = terrain_map.heightfield, terrain_map.tile_origins[0, 0]
    else:
        heightfield, origin = terrain.flat_heightfield(), np.zeros(3)
    model = legged.load_scene(MODULES[robot].SCENE_XML, heightfield, physics_dt)
    floor = model.geom("floor").id
    robot_geoms = np.arange(model.ngeom) != floor
    model.geom_contype[robot_geoms] = 0  # robot geoms never collide with each other...
    model.geom_conaffinity[robot_geoms] = 1  # ...but all of them with the floor (contype 1)
    # MuJoCo's broad phase first filters body pairs by these, compiled from the geoms' flags
    # (without this only the bodies holding a foot would reach the floor).
    model.body_contype[1:], model.body_conaffinity[1:] = 0, 1
    model.opt.iterations, model.opt.ls_iterations = 100, 50
    return model, heightfield, np.asarray(origin, np.float64)


def proprio_frame(data: mujoco.MjData, command, last_action, default_joint_pos) -> np.ndarray:
    """(45,) the observation frame of policy.json (both robots), from MjData as a robot's
    sensors give it: MuJoCo's free-joint angular velocity is in the base frame (the IMU's gyro),
    gravity is rotated into the base frame (the IMU's orientation estimate)."""
    rot = data.xmat[1].reshape(3, 3)  # the trunk, body 1: base -> world
    kin = {"ang_vel": data.qvel[3:6], "gravity": rot.T @ np.array([0.0, 0.0, -1.0]),
           "q": data.qpos[7:19], "qd": data.qvel[6:18]}
    return np.asarray(legged.proprio_frame(kin, command, last_action, default_joint_pos),
                      np.float64)


def floor_contacts(model: mujoco.MjModel, data: mujoco.MjData) -> set:
    """The robot geoms touching the floor now (MjData's contacts)."""
    floor = model.geom("floor").id
    return {c.geom2 if c.geom1 == floor else c.geom1
            for c in data.contact[:data.ncon] if floor in (c.geom1, c.geom2)}


# ------------------------------------------------------------------ each env's bookkeeping


class AliengoWatch:
    """The Aliengo env's bookkeeping, from MjData after each control step: forward velocity
    and R_task in the base frame, and its fall, which ends the episode as in training: a robot
    geom other than the feet and calves on the floor, |roll| > 0.8, |pitch| > 1.0 or the base
    below 0.15 m over the ground."""

    ends_at_fall = True

    def __init__(self, model, ground_height, command):
        self.model, self.ground_height, self.command = model, ground_height, command
        self.allowed = {model.geom(f"{leg}_{part}").id
                        for leg in aliengo.LEGS for part in ("foot", "calf")}

    def __call__(self, data) -> dict:
        rot = data.xmat[1].reshape(3, 3)
        lin_vel, ang_vel = rot.T @ data.qvel[:3], data.qvel[3:6]  # base frame
        task = (aliengo.TASK_REWARD_SCALES["tracking_lin_vel"]
                * rewards.tracking_lin_vel(lin_vel[:2], self.command[:2])
                + aliengo.TASK_REWARD_SCALES["tracking_ang_vel"]
                * rewards.tracking_ang_vel(ang_vel[2], self.command[2]))
        roll, pitch = np.arctan2(rot[2, 1], rot[2, 2]), np.arcsin(np.clip(-rot[2, 0], -1, 1))
        height = data.qpos[2] - self.ground_height(data.qpos[:2])
        fell = (bool(floor_contacts(self.model, data) - self.allowed)
                or abs(roll) > 0.8 or abs(pitch) > 1.0 or height < 0.15)
        return {"vx": float(lin_vel[0]), "task_reward": float(task), "fell": bool(fell),
                "stood_up": 0.0}


@functools.lru_cache(maxsize=None)
def _biped_env() -> a1_biped.A1BipedEnv:
    """The evaluation's biped env (falls do not end the episode), for its functions. Built
    eagerly even when first called inside biped_bookkeeping's trace: the cached env must hold
    arrays, not that trace's tracers, or any retrace fails with UnexpectedTracerError."""
    with jax.ensure_compile_time_eval():
        return a1_biped.A1BipedEnv(a1_biped.A1BipedConfig(
            randomise=False, obs_noise=0.0, terminate_on_fall=False))


@jax.jit
def biped_bookkeeping(qpos, qvel, geom_xpos, link_contacts, command, stood_up, down) -> dict:
    """A1BipedEnv.step's bookkeeping with the env's own functions, from MjData's arrays:
    kinematics in the heading frame, foot contacts, standing up, the fall (trunk on the floor
    or base below 0.12 m; once stood up also a front thigh, calf or foot on the floor or base
    below 0.3 m), counted once until it stands up again, r_ori and R_task. link_contacts (9,)
    are a1_biped.P_LINKS' floor contacts, from MjData here (geometric in training)."""
    env = _biped_env()
    data = types.SimpleNamespace(qpos=qpos, qvel=qvel, geom_xpos=geom_xpos)
    kin = env._kinematics(data)
    feet = env._foot_contacts(data)
    finite = jnp.all(jnp.isfinite(qpos)) & jnp.all(jnp.isfinite(qvel))
    standing = env._is_standing(kin, feet)
    falling = env._falls(kin, feet, link_contacts, stood_up, finite)
    r_ori = rewards.orientation_alignment(kin["v_f"], kin["v_star"])
    scales = a1_biped.TASK_REWARD_SCALES
    task = r_ori * (scales["tracking_lin_vel"] * rewards.tracking_lin_vel(kin["lin_vel"][:2],
                                                                          command[:2])
                    + scales["tracking_ang_vel"] * rewards.tracking_ang_vel(kin["yaw_rate"],
                                                                            command[2]))
    return {  # as in A1BipedEnv.step
        "vx": kin["lin_vel"][0], "task_reward": task, "r_ori": r_ori,
        "fell": falling & (down == 0),
        "stood_up": (((stood_up > 0) | standing) & ~falling).astype(jnp.float32),
        "down": jnp.where(standing & ~falling, False, (down > 0) | falling).astype(jnp.float32),
    }


class BipedWatch:
    """The A1 biped env's bookkeeping (biped_bookkeeping), from MjData after each control step;
    falls do not end the episode (terminate_on_fall=False, as in evaluate.py)."""

    ends_at_fall = False

    def __init__(self, model, command):
        self.model, self.command = model, jnp.asarray(command, jnp.float32)
        self.links = [model.geom(name).id for name in a1_biped.P_LINKS]
        self.stood_up = self.down = jnp.float32(0.0)

    def __call__(self, data) -> dict:
        touching = floor_contacts(self.model, data)
        links = np.array([g in touching for g in self.links], np.float32)
        out = biped_bookkeeping(data.qpos, data.qvel, data.geom_xpos, links, self.command,
                                self.stood_up, self.down)
        self.stood_up, self.down = out["stood_up"], out["down"]
        return {"vx": float(out["vx"]), "task_reward": float(out["task_reward"]),
                "fell": bool(out["fell"]), "stood_up": float(out["stood_up"]),
                "r_ori": float(out["r_ori"])}


def force_function(protocol: str, axis: str, seed: int):
    """evaluate.py's force schedule for one episode: jitted (control step, trunk rotation
    (3, 3)) -> (3,) N, world frame; biped-impulse pushes along the heading frame's axis."""
    rngs = jax.random.split(jax.random.PRNGKey(seed), 1)
    schedules = {
        "none": lambda step, yaw: evaluate.no_force(step, rngs),
        "continuous": lambda step, yaw: evaluate.continuous_force(step, rngs),
        "sudden": lambda step, yaw: evaluate.sudden_force(step, rngs),
        "biped-impulse": lambda step, yaw: evaluate.biped_impulse_force(
            step, rngs, yaw, AXES.index(axis)),
    }
    schedule = schedules[protocol]
    return jax.jit(lambda step, rot: schedule(step, a1_biped.heading_yaw(rot)[None])[0])


# ------------------------------------------------------------------ one episode


def run(export_dir: str, protocol: str = "none", terrain_name: str = "flat",
        difficulty: float = 0.5, seconds: float = 20.0, physics_dt: float = 0.002,
        seed: int = 0, open_viewer=None, command=None, axis: str = "x") -> dict:
    """One episode. Returns metrics plus the per-step records (vx, force, qpos, ...).
    command: (vx, vy, yaw rate), default DEFAULT_COMMAND[robot].
    open_viewer(model, data), if given, returns a viewer synced after every control step.
    Raises ValueError (one line) for a malformed export (deploy.numpy_policy.ExportFileError)
    or a protocol or terrain the policy's robot does not run."""
    policy = NumpyPolicy(os.path.join(export_dir, "policy.npz"),
                         os.path.join(export_dir, "policy.json"))
    manifest = policy.manifest
    check_robot(manifest, protocol, terrain_name)
    robot = manifest["robot"]
    module = MODULES[robot]
    command = np.asarray(DEFAULT_COMMAND[robot] if command is None else command, np.float64)
    model, field, origin = full_contact_model(robot, terrain_name, difficulty, physics_dt)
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

    # The env's reset, nominal: standing on four legs in the default pose, facing +x, the
    # lowest foot 5 mm above the ground.
    data = mujoco.MjData(model)
    data.qpos[:3] = origin
    data.qpos[3:7] = (1.0, 0.0, 0.0, 0.0)
    data.qpos[7:19] = default_joint_pos
    mujoco.mj_kinematics(model, data)
    feet = np.array([data.geom_xpos[model.geom(f"{leg}_foot").id] for leg in module.LEGS])
    radius = model.geom_size[model.geom("FR_foot").id, 0]
    data.qpos[2] += max(ground_height(f[:2]) - f[2] for f in feet) + radius + 0.005
    mujoco.mj_forward(model, data)

    force_fn = force_function(protocol, axis, seed)
    trunk = model.body("trunk").id
    watch = (AliengoWatch(model, ground_height, command) if robot == "aliengo"
             else BipedWatch(model, command))

    viewer = None if open_viewer is None else open_viewer(model, data)
    last_action = np.zeros(12)
    frame = proprio_frame(data, command, last_action, default_joint_pos)
    history = np.tile(frame, (history_length, 1))
    steps = int(round(seconds / control_dt))
    records = {"force": [], "qpos": []}
    for step in range(steps):
        action = np.clip(policy.act(history.reshape(-1)), -policy.action_clip, policy.action_clip)
        q_target = default_joint_pos + policy.action_scale * action
        force = np.asarray(force_fn(step, data.xmat[trunk].reshape(3, 3)))
        data.xfrc_applied[trunk, :3] = force
        for _ in range(substeps):  # the robot's low-level PD loop
            tau = kp * (q_target - data.qpos[7:19]) - kd * data.qvel[6:18]
            data.ctrl[:] = np.clip(tau, -torque_limit, torque_limit)
            mujoco.mj_step(model, data)
        if viewer is not None:
            viewer.sync()
        for name, value in watch(data).items():
            records.setdefault(name, []).append(value)
        records["force"].append(force)
        records["qpos"].append(data.qpos.copy())
        if records["fell"][-1] and watch.ends_at_fall:
            break
        last_action = action
        frame = proprio_frame(data, command, last_action, default_joint_pos)
        history = np.concatenate([history[1:], frame[None]])
    if viewer is not None:
        viewer.close()

    # evaluate.py's metrics, as one seed; after the Aliengo's fall it counts as stopped.
    records = {k: np.asarray(v) for k, v in records.items()}
    records["cost"] = np.maximum(module.R_TASK_MAX - records["task_reward"], 0.0)

    def padded(name):  # (steps, 1), zeros after an Aliengo's fall (masked as stopped)
        value = records[name].astype(np.float64)
        return np.concatenate([value, np.zeros((steps - len(value),) + value.shape[1:])])[:, None]

    per_seed, _ = evaluate.episode_metrics(
        {k: padded(k) for k in ("vx", "cost", "task_reward", "fell", "stood_up", "force")},
        command[0], control_dt, module.R_TASK_MAX, stop_at_fall=watch.ends_at_fall)
    metrics = {k: float(v[0]) for k, v in per_seed.items()}
    fell = metrics.pop("fell") > 0
    time_to_fall = metrics.pop("time_to_first_fall_s")
    if robot == "a1_biped":
        metrics["mean_r_ori"] = float(records["r_ori"].mean())
    else:
        del metrics["stood_up_fraction"]
    return {
        "robot": robot, "protocol": protocol,
        "axis": axis if protocol == "biped-impulse" else None, "terrain": terrain_name,
        "difficulty": difficulty, "command": command.tolist(), "physics_dt": physics_dt,
        "seconds": seconds, "seed": seed,
        "fell": fell, "time_to_fall_s": time_to_fall if fell else None, **metrics,
        "records": records,
    }


def summary(result: dict) -> str:
    """One line: velocity, tracking, falls (and for the biped the time stood up)."""
    line = (f"{result['robot']}, {result['protocol']} on {result['terrain']}: mean vx "
            f"{result['mean_vx']:.2f} m/s, tracking error {result['tracking_error']:.2f} m/s, "
            f"{'fell at %.2f s' % result['time_to_fall_s'] if result['fell'] else 'no fall'}")
    if result["robot"] == "a1_biped":
        line += (f", {int(result['falls'])} falls, stood up {result['stood_up_fraction']:.0%} "
                 f"of the time, mean r_ori {result['mean_r_ori']:.2f}")
    return line


def main(argv=None, args: Optional[Args] = None) -> int:
    """Runs and writes the metrics (args, if given, instead of parsing argv): exit code."""
    args = parse(argv) if args is None else args
    try:
        validate(args)
    except UserError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    run_utils.use_compile_cache()
    open_viewer = None
    if args.viewer:
        import mujoco.viewer

        open_viewer = mujoco.viewer.launch_passive
    result = run(args.export_dir, args.protocol, args.terrain, args.difficulty, args.seconds,
                 args.physics_dt, args.seed, open_viewer, args.command, args.axis)
    records = result.pop("records")
    out = out_path(args)
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    with open(out, "w") as f:
        json.dump(result, f, indent=2)
    print(f"{summary(result)}; wrote {out}")
    if args.video:
        model, _, _ = full_contact_model(result["robot"], args.terrain, args.difficulty,
                                         args.physics_dt)
        env = types.SimpleNamespace(mj_model=model, trunk_body_id=model.body("trunk").id)
        os.makedirs(os.path.dirname(os.path.abspath(args.video)), exist_ok=True)
        try:
            evaluate.render_video(env, records["qpos"], records["force"], args.video, 0.02)
            print(f"wrote {args.video}")
        except RuntimeError as error:
            print(f"no video: {error}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main(args=ARGS))
