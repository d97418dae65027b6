"""Evaluating policies under the paper's disturbance protocols (Section 5), with 95% confidence
intervals over seeds.

    python evaluate.py --policy runs/ours/policy.npz --protocol sudden --terrain stairs_up
    python evaluate.py --policy a/policy.npz b/policy.npz --labels ours baseline \\
        --protocol continuous --terrain discrete --difficulty 0.5
    python evaluate.py --policy x/policy.npz --protocol attack --attacker x_attack/attacker.npz
    python evaluate.py --policy a/policy.npz b/policy.npz --protocol sudden \\
        --push-force 50 75 100 125 150                  # a sweep of push magnitudes, N
    python evaluate.py --policy biped/policy.npz --protocol biped-impulse --axis both

Each seed is one episode of one environment (its own domain randomisation, spawn, observation
noise and force draws); all seeds of a policy run as one jitted `lax.scan` over vmapped envs.
Every policy sees the same seeds, so the scheduled forces are identical across policies.
Outputs in `--out-dir`: `metrics.json` (per-seed and aggregated metrics, the mean velocity
curves), `tracking_{label}.png` per policy, `comparison.png` for several policies, and with
`--video` `video_{label}.mp4`; a sweep of push magnitudes writes `sweep.png` (the metrics against
the magnitude) and names each run's files `..._{magnitude}N`. README.md ("Evaluation")
describes the protocols and metrics.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import shutil
import subprocess
import sys
import time
from typing import Optional

import run_utils
from run_utils import UserError, check_command, check_seed, output_problem

if "--video" in sys.argv:  # MuJoCo picks its OpenGL backend when it is imported
    os.environ.setdefault("MUJOCO_GL", "egl")

# ---------------------------------------------------------------------------------------------
# Args
# ---------------------------------------------------------------------------------------------

# The protocols (Section 5) and the robots they apply to.
PROTOCOLS = ("none", "continuous", "sudden", "attack", "biped-impulse")
ROBOT_PROTOCOLS = {
    "aliengo": ("none", "continuous", "sudden", "attack"),
    "a1_biped": ("none", "biped-impulse"),
}
AXES = ("x", "y", "both")


@dataclasses.dataclass
class Args:
    policy: tuple[str, ...] = ()
    """policy files (policy.npz written by hinf_ppo_aliengo.py or hinf_ppo_a1_biped.py); several
    are compared, and must be of one robot"""
    labels: tuple[str, ...] = ()
    """a name per policy for the legends and file names; default: each policy's folder name"""
    protocol: str = "continuous"
    """none | continuous (0-100 N each step, Section 5.1) | sudden (150 N for 0.5 s every 4 s,
    Section 5.2) | attack (a trained attacker, Section 5.3) | biped-impulse (A1 biped: 100-150 N
    for 0.2 s every 5 s along x or y, Section 5.4)"""
    push_force: tuple[float, ...] = (150.0,)
    """--protocol sudden: the push magnitude, N (the paper's 150 N by default); several run a
    sweep, every policy at every magnitude on the same seeds and push directions, with the
    metrics per magnitude in metrics.json"""
    attacker: tuple[str, ...] = ()
    """--protocol attack: attacker files (attacker.npz from attack_disturber.py), one for all
    policies or one per policy, in the order of --policy"""
    terrain: str = "flat"
    """flat | a tile type at --difficulty: rough_slope_up, rough_slope_down, stairs_up,
    stairs_down, discrete, slope_up, slope_down (the biped: flat only)"""
    difficulty: float = 0.5
    """terrain difficulty in [0, 1] (slope 0.4 d, stair riser 0.05 + 0.18 d m, blocks up to
    0.05 + 0.2 d m)"""
    seeds: int = 32
    """episodes per policy (the paper: 32)"""
    episode_s: float = 20.0
    """episode length, s"""
    axis: str = "both"
    """--protocol biped-impulse: push along the robot's heading x, its y, or both (two runs)"""
    command_vx: Optional[float] = None
    """commanded forward velocity, m/s; default 1.0 for the Aliengo (Section 5.1), 0.0 for the
    biped (it stands on its hind legs)"""
    randomise: bool = True
    """Table 3 domain randomisation per episode, as in training (--no-randomise: nominal robot)"""
    out_dir: Optional[str] = None
    """output folder; default runs/eval__{policies' labels}__{protocol}__{terrain}"""
    video: bool = False
    """also render seed 0's episode of each policy to video_{label}.mp4 (needs an OpenGL backend:
    EGL by default, MUJOCO_GL=osmesa for OSMesa; and imageio-ffmpeg or ffmpeg)"""
    seed: int = 0
    """seed of the seeds: episode s uses fold_in(PRNGKey(seed), s)"""


def default_labels(paths) -> list:
    """Each policy's folder name for runs/NAME/policy.npz, else the file name without .npz;
    numbered where they repeat."""
    names = []
    for path in paths:
        stem = os.path.splitext(os.path.basename(path))[0]
        names.append(os.path.basename(os.path.dirname(os.path.abspath(path)))
                     if stem == "policy" else stem)
    return [f"{n}-{i}" if names.count(n) > 1 else n for i, n in enumerate(names)]


def default_out_dir(args: Args) -> str:
    """runs/eval__{policies}__{protocol}__{terrain}: the policies' labels name the folder, so
    that evaluating another policy does not overwrite this one's results."""
    names = "+".join(file_label(label) for label in args.labels or default_labels(args.policy))
    if len(names) > 120:  # a folder name is at most 255 bytes
        names = names[:120] + f"+{len(args.policy)}"
    protocol = args.protocol
    if protocol == "sudden" and tuple(args.push_force) != (DEFAULT_PUSH_FORCE,):
        protocol += "_" + "-".join(f"{force:g}" for force in args.push_force) + "N"
    return os.path.join("runs", f"eval__{names}__{protocol}__{args.terrain}")


def file_label(label: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", label)


DEFAULT_PUSH_FORCE = 150.0  # N, Section 5.2 (SUDDEN_FORCE below; Args' default)


def validate(args: Args) -> Args:
    """Everything that can be checked without reading files or building an env; all but the
    terrain's name before the heavy imports."""
    if not args.policy:
        raise UserError("--policy: give at least one policy file")
    if args.protocol not in PROTOCOLS:
        raise UserError(f"--protocol: unknown protocol {args.protocol!r}; "
                        f"choose one of {', '.join(PROTOCOLS)}")
    if args.labels and len(args.labels) != len(args.policy):
        raise UserError(f"--labels: {len(args.labels)} labels for {len(args.policy)} policies")
    if len(set(args.labels)) != len(args.labels):
        raise UserError("--labels: labels must differ")
    if args.protocol == "attack":
        if len(args.attacker) not in (1, len(args.policy)):
            raise UserError(f"--attacker: --protocol attack needs one attacker file or one per "
                            f"policy ({len(args.policy)}), got {len(args.attacker)}")
    elif args.attacker:
        raise UserError(f"--attacker: only used with --protocol attack, not {args.protocol}")
    args.push_force = tuple(float(force) for force in args.push_force)
    if not args.push_force:
        raise UserError("--push-force: give at least one push magnitude (N)")
    if args.protocol != "sudden" and args.push_force != (DEFAULT_PUSH_FORCE,):
        raise UserError(f"--push-force: only used with --protocol sudden, not {args.protocol}")
    for force in args.push_force:
        if not (math.isfinite(force) and force > 0.0):
            raise UserError(f"--push-force: must be positive, finite magnitudes (N), got "
                            f"{force:g}")
    if len(set(args.push_force)) != len(args.push_force):
        raise UserError(f"--push-force: magnitudes must differ, got "
                        f"{' '.join(f'{f:g}' for f in args.push_force)}")
    if args.terrain == "curriculum":
        raise UserError("--terrain: curriculum is the training map; evaluate on flat or one "
                        "tile type (rough_slope_up, stairs_up, discrete, ...)")
    if not 0.0 <= args.difficulty <= 1.0:
        raise UserError(f"--difficulty: must be in [0, 1], got {args.difficulty}")
    if args.seeds < 1:
        raise UserError(f"--seeds: must be >= 1, got {args.seeds}")
    if not 0.02 <= args.episode_s < math.inf:
        raise UserError(f"--episode-s: must be finite and at least one control step (0.02 s), "
                        f"got {args.episode_s}")
    if args.axis not in AXES:
        raise UserError(f"--axis: must be one of {', '.join(AXES)}, got {args.axis!r}")
    if args.command_vx is not None and not math.isfinite(args.command_vx):
        raise UserError(f"--command-vx: must be a finite velocity (m/s), got {args.command_vx}")
    check_seed(args.seed)
    if any(not label.strip() for label in args.labels):
        raise UserError("--labels: a label is empty")
    if args.out_dir is None:
        args.out_dir = default_out_dir(args)
    problem = output_problem(args.out_dir, folder=True)
    if problem:
        raise UserError(f"--out-dir: {problem}")
    from envs.terrain import TILE_TYPES  # last: the heavy imports

    if args.terrain not in ("flat",) + TILE_TYPES:
        raise UserError(f"--terrain: unknown terrain {args.terrain!r}; choose flat or one of "
                        f"{', '.join(TILE_TYPES)}")
    return args


def parse(argv: Optional[list[str]] = None) -> Args:
    """The flags in argv (default sys.argv[1:]); tyro exits with code 2 on one it cannot parse."""
    return run_utils.parse_flags(Args, argv, description=run_utils.description(__doc__))


def refused(error: UserError) -> int:
    """A mistake as the command line reports it: one stderr line, exit code 2."""
    print(f"error: {error}", file=sys.stderr)
    return 2


if __name__ == "__main__":  # a mistaken flag is refused before the heavy imports below (seconds)
    ARGS = parse()
    try:
        validate(ARGS)
    except UserError as error:
        sys.exit(refused(error))

# Heavy imports after Args.
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from envs import A1BipedConfig, A1BipedEnv, AliengoConfig, AliengoEnv, disturbance  # noqa: E402
from envs import a1_biped, aliengo  # noqa: E402
from envs.policy import (MLPFile, PolicyFileError, attacker_force, load_attacker,  # noqa: E402
                         load_policy)

# ---------------------------------------------------------------------------------------------
# The force schedules: pure, jittable functions of (control step, per-seed keys) -> (seeds, 3)
# newtons, world frame. A protocol's randomness for seed i comes only from rngs[i], so a seed's
# forces do not depend on how many seeds run, nor on the policy.
# ---------------------------------------------------------------------------------------------

CONTROL_DT = 0.02  # s, both robots' policy period
# Section 5.1: "random continuous disturbances ... drawn from a uniform distribution ranging
# from 0-100N with the same frequency as controllers". Direction uniform on the sphere, as the
# training disturbers (envs/disturbance.py).
CONTINUOUS_MAX_FORCE = 100.0  # N
# Section 5.2: "an intensity of 150N and a random direction sampled uniformly ... applied every
# 4 seconds and last 0.5 seconds". The first push comes at 4 s (the robot has started walking),
# then 8, 12, 16 s; each push keeps one direction, drawn per push and seed.
SUDDEN_FORCE = DEFAULT_PUSH_FORCE  # N; --push-force sets another (a runtime input)
SUDDEN_PERIOD_S = 4.0
SUDDEN_DURATION_S = 0.5
# Section 5.4: "Every 5 seconds, the robot receives a large external force with an intensity of
# 100N to 150N that lasts 0.2 seconds ... directions of the forces are set to x, y axes". Read
# as the robot's heading frame (its reset yaw is random, so world x and y would be the same
# experiment): pushes at 5, 10, 15 s, magnitude uniform in [100, 150] N and sign +-1 with equal
# chance, drawn per push and seed, along the heading-frame x or y axis, horizontal; the
# direction follows the heading during the 0.2 s.
BIPED_FORCE_RANGE = (100.0, 150.0)  # N
BIPED_PERIOD_S = 5.0
BIPED_DURATION_S = 0.2
# The env clips forces at max_force: every scheduled protocol runs with the largest of them, so
# that none/continuous/sudden on one terrain compile to one program (the schedule is a runtime
# input); the attacker clips its own output at its meta["max_force"]. A --push-force above it
# raises the clip to that push (another program).
EVAL_MAX_FORCE = 150.0  # N
SCHEDULE_IDS = {"none": 0, "continuous": 1, "sudden": 2, "biped-impulse": 3}
# The sudden protocol at another magnitude than 150 N (--push-force): its own branch, so that
# the paper's 150 N keeps its program's constant, and its results stay bit-identical (XLA
# rounds a constant's product with the push direction differently from a runtime scalar's).
SUDDEN_AT_MAGNITUDE_ID = 4
AXIS_IDS = {"x": 0, "y": 1}


def _steps(seconds: float, dt: float) -> int:
    return int(round(seconds / dt))


def push_window(step, period_steps: int, duration_steps: int):
    """(push index k, active): push k >= 1 starts at step k * period and lasts duration steps."""
    index = step // period_steps
    return index, (index >= 1) & (step % period_steps < duration_steps)


def _fold(rngs, data):
    return jax.vmap(jax.random.fold_in, (0, None))(rngs, data)


def no_force(step, rngs, dt=CONTROL_DT):
    return jnp.zeros((rngs.shape[0], 3))


def continuous_force(step, rngs, dt=CONTROL_DT):
    """Section 5.1: a new force every control step, magnitude uniform in [0, 100] N, direction
    uniform on the sphere."""
    keys = _fold(rngs, step)
    return jax.vmap(lambda k: disturbance.uniform_force(k, CONTINUOUS_MAX_FORCE))(keys)


def sudden_force(step, rngs, dt=CONTROL_DT, magnitude=SUDDEN_FORCE):
    """Section 5.2: 150 N (or magnitude, N) for 0.5 s every 4 s (first at 4 s), one uniformly
    random direction (on the sphere) per push. The directions do not depend on the magnitude,
    so a sweep of magnitudes pushes each seed the same ways."""
    index, active = push_window(step, _steps(SUDDEN_PERIOD_S, dt), _steps(SUDDEN_DURATION_S, dt))
    directions = jax.vmap(disturbance.random_direction)(_fold(rngs, index))
    return jnp.where(active, magnitude, 0.0) * directions


def biped_impulse_force(step, rngs, heading, axis, dt=CONTROL_DT):
    """Section 5.4: every 5 s (first at 5 s) for 0.2 s, magnitude uniform in [100, 150] N, sign
    +-1, along the heading frame's x (axis 0) or y (axis 1); heading (seeds,) is each robot's
    yaw (rad), which turns the force into the world frame."""
    index, active = push_window(step, _steps(BIPED_PERIOD_S, dt), _steps(BIPED_DURATION_S, dt))

    def one(key, yaw):
        k_magnitude, k_sign = jax.random.split(key)
        magnitude = jax.random.uniform(k_magnitude, (), jnp.float32, *BIPED_FORCE_RANGE)
        sign = jnp.where(jax.random.bernoulli(k_sign), 1.0, -1.0)
        local = sign * magnitude * jnp.eye(3)[axis]  # heading frame
        c, s = jnp.cos(yaw), jnp.sin(yaw)
        return jnp.array([c * local[0] - s * local[1], s * local[0] + c * local[1], 0.0])

    forces = jax.vmap(one)(_fold(rngs, index), heading)
    return jnp.where(active, forces, 0.0)


def scheduled_force(schedule_id, step, rngs, heading, axis, dt=CONTROL_DT,
                    push_force=SUDDEN_FORCE):
    """The scheduled protocols behind one runtime switch (SCHEDULE_IDS, and
    SUDDEN_AT_MAGNITUDE_ID: the sudden protocol at push_force N, a runtime scalar)."""
    branches = [
        lambda s, r, h, a: no_force(s, r, dt),
        lambda s, r, h, a: continuous_force(s, r, dt),
        lambda s, r, h, a: sudden_force(s, r, dt),
        lambda s, r, h, a: biped_impulse_force(s, r, h, a, dt),
        lambda s, r, h, a: sudden_force(s, r, dt, push_force),
    ]
    return jax.lax.switch(schedule_id, branches, step, rngs, heading, axis)


def attack_force(attacker: MLPFile, privileged_obs):
    """Section 5.3: the attacker's deterministic (mean) force for each robot's privileged
    observation (seeds, P), norm clipped to its meta["max_force"]: (seeds, 3) N, world frame."""
    return attacker_force(attacker, privileged_obs)


def force_events(protocol: str, num_steps: int, dt: float = CONTROL_DT) -> list:
    """[(start s, end s), ...] of the pushes of a protocol with discrete pushes, for figures."""
    if protocol == "sudden":
        period, duration = _steps(SUDDEN_PERIOD_S, dt), _steps(SUDDEN_DURATION_S, dt)
    elif protocol == "biped-impulse":
        period, duration = _steps(BIPED_PERIOD_S, dt), _steps(BIPED_DURATION_S, dt)
    else:
        return []
    return [(round(k * period * dt, 6), round(min(k * period + duration, num_steps) * dt, 6))
            for k in range(1, num_steps // period + 1) if k * period < num_steps]


# ---------------------------------------------------------------------------------------------
# Falls, metrics, confidence intervals (NumPy, pure)
# ---------------------------------------------------------------------------------------------


def after_fall_mask(fell: np.ndarray) -> np.ndarray:
    """(T, n) bool: True from the step of the first fall on."""
    return np.cumsum(np.asarray(fell) > 0, axis=0) > 0


def first_fall_step(fell: np.ndarray) -> np.ndarray:
    """(n,) index of the first step with a fall, T where none."""
    fell = np.asarray(fell) > 0
    return np.where(fell.any(axis=0), fell.argmax(axis=0), fell.shape[0])


def count_falls(fell: np.ndarray) -> np.ndarray:
    """(n,) falls in (T, n) fall flags: each run of consecutive flagged steps is one fall (the
    envs flag only the step a fall happens, so this is their sum; a flag held high counts once)."""
    fell = np.asarray(fell) > 0
    before = np.concatenate([np.zeros_like(fell[:1]), fell[:-1]], axis=0)
    return (fell & ~before).sum(axis=0)


def t_quantile(p: float, dof: int) -> float:
    """Student t quantile (scipy)."""
    from scipy import stats

    return float(stats.t.ppf(p, dof))


def confidence_interval(values, confidence: float = 0.95) -> dict:
    """Mean and Student t interval over seeds: mean +- t_{(1+c)/2, n-1} s / sqrt(n), s the
    sample standard deviation (ddof 1). With one value the interval is undefined (None)."""
    values = np.asarray(values, np.float64)
    n = values.size
    mean = float(values.mean())
    if n < 2:
        return {"mean": mean, "ci95": None, "low": None, "high": None, "std": None, "n": n}
    std = float(values.std(ddof=1))
    half = t_quantile(0.5 + confidence / 2, n - 1) * std / math.sqrt(n)
    return {"mean": mean, "ci95": half, "low": mean - half, "high": mean + half, "std": std,
            "n": n}


def curve_interval(values: np.ndarray, confidence: float = 0.95):
    """(T, n) -> mean, low, high (T,) with the t interval of confidence_interval per step."""
    values = np.asarray(values, np.float64)
    mean = values.mean(axis=1)
    n = values.shape[1]
    if n < 2:
        return mean, mean, mean
    half = t_quantile(0.5 + confidence / 2, n - 1) * values.std(axis=1, ddof=1) / math.sqrt(n)
    return mean, mean - half, mean + half


def episode_metrics(records: dict, command_vx: float, dt: float, r_task_max: float,
                    stop_at_fall: bool) -> tuple[dict, np.ndarray]:
    """Per-seed metrics from a recorded rollout, and the (T, n) forward-velocity curve they use.

    records: (T, n) arrays vx (m/s), cost, task_reward, fell (1 on a fall's step), stood_up,
    and force (T, n, 3) N. With stop_at_fall (the Aliengo, whose episode ends at a fall), from
    the fall's step on the robot counts as stopped: vx 0, task reward 0, cost R_task_max.
    """
    fell = np.asarray(records["fell"]) > 0
    vx = np.asarray(records["vx"], np.float64)
    cost = np.asarray(records["cost"], np.float64)
    task = np.asarray(records["task_reward"], np.float64)
    num_steps = fell.shape[0]
    if stop_at_fall:
        gone = after_fall_mask(fell)
        vx = np.where(gone, 0.0, vx)
        cost = np.where(gone, r_task_max, cost)
        task = np.where(gone, 0.0, task)
    first = first_fall_step(fell)
    per_seed = {
        "mean_vx": vx.mean(axis=0),
        "tracking_error": np.abs(vx - command_vx).mean(axis=0),
        "fell": fell.any(axis=0).astype(np.float64),
        "falls": count_falls(fell).astype(np.float64),
        # censored at the episode length when the robot never fell
        "time_to_first_fall_s": np.minimum(first + 1, num_steps) * dt,
        "mean_cost": cost.mean(axis=0),
        "mean_task_reward": task.mean(axis=0),
        "mean_force_N": np.linalg.norm(np.asarray(records["force"]), axis=-1).mean(axis=0),
        "stood_up_fraction": np.asarray(records["stood_up"], np.float64).mean(axis=0),
    }
    return per_seed, vx


# ---------------------------------------------------------------------------------------------
# Envs, policies, the rollout
# ---------------------------------------------------------------------------------------------


def make_env(robot: str, args: Args, max_force: float):
    if robot == "aliengo":
        return AliengoEnv(AliengoConfig(
            terrain=args.terrain, terrain_difficulty=args.difficulty,
            fixed_command=(args.command_vx, 0.0, 0.0), max_force=max_force,
            randomise=args.randomise, episode_length_s=args.episode_s))
    return A1BipedEnv(A1BipedConfig(
        fixed_command=(args.command_vx, 0.0, 0.0), max_force=max_force,
        randomise=args.randomise, episode_length_s=args.episode_s, terminate_on_fall=False))


def mlp_arrays(mlp: MLPFile, max_force: Optional[float] = None) -> dict:
    """The network's arrays as a pytree, passed to the jitted rollout as an argument (so that
    policies of one architecture share one compiled program)."""
    arrays = {"layers": tuple((jnp.asarray(k), jnp.asarray(b)) for k, b in mlp.layers),
              "estimator": tuple((jnp.asarray(k), jnp.asarray(b)) for k, b in mlp.estimator),
              "log_std": jnp.asarray(mlp.log_std), "obs_mean": jnp.asarray(mlp.obs_mean),
              "obs_var": jnp.asarray(mlp.obs_var)}
    if max_force is not None:
        arrays["max_force"] = jnp.float32(max_force)
    return arrays


def as_mlp(arrays: dict) -> MLPFile:
    return MLPFile(arrays["layers"], arrays["log_std"], arrays["obs_mean"], arrays["obs_var"],
                   {"max_force": arrays.get("max_force")}, arrays["estimator"])


def tree_where(mask, on_true, on_false):
    def select(a, b):
        return jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - mask.ndim)), a, b)

    return jax.tree.map(select, on_true, on_false)


def make_rollout(env, robot: str, num_steps: int):
    """A jitted rollout(policy_arrays, attacker_arrays or None, schedule_id, axis, reset_keys,
    force_keys, push_force) -> records of (num_steps, seeds, ...) arrays; push_force (N, a
    runtime scalar: one program for every magnitude) is the sudden protocol's.

    Actions are the policy's mean. The Aliengo's episode ends at a fall: that robot's state is
    frozen from then on (its records are masked by episode_metrics). The biped runs on after a
    fall (terminate_on_fall=False), so that every fall of the episode is counted.
    """
    freeze = robot == "aliengo"
    module = aliengo if robot == "aliengo" else a1_biped
    lin_vel = module.privileged_slice("lin_vel")
    lin_vel_scale = module.OBS_SCALES["lin_vel"]
    terrain_map = getattr(env, "terrain_map", None)
    inner_tiles = terrain_map is not None and terrain_map.num_levels == 4

    def reset(key):
        if inner_tiles:
            # The four inner tiles of the 4 x 4 evaluation map: at least 12 m of terrain ahead
            # (3 tiles half-tile) whatever the heading, 12 s at 1 m/s, before the flat border.
            k_level, k_column, key = jax.random.split(key, 3)
            return env.reset_on_tile(key, jax.random.randint(k_level, (), 1, 3),
                                     jax.random.randint(k_column, (), 1, 3))
        return env.reset(key)

    def heading(qpos):
        return a1_biped.heading_yaw(aliengo.quat_to_rot(qpos[3:7]))

    @jax.jit
    def rollout(policy_arrays, attacker_arrays, schedule_id, axis, reset_keys, force_keys,
                push_force=jnp.float32(SUDDEN_FORCE)):
        policy = as_mlp(policy_arrays)
        state = jax.vmap(reset)(reset_keys)
        fallen = jnp.zeros(reset_keys.shape[0], bool)

        def step(carry, t):
            state, fallen = carry
            if attacker_arrays is not None:
                force = attack_force(as_mlp(attacker_arrays), state.obs["privileged_state"])
            else:
                yaw = jax.vmap(heading)(state.pipeline_state.qpos)
                force = scheduled_force(schedule_id, t, force_keys, yaw, axis, env.dt,
                                        push_force)
            info = dict(state.info, disturbance=force)
            action = policy.mean(state.obs["state"])
            stepped = jax.vmap(env.step)(state.replace(info=info), action)
            fell_now = stepped.info["fell"] > 0
            if freeze:
                fell = fell_now & ~fallen
                next_state = tree_where(fallen, state, stepped)
                fallen = fallen | fell_now
            else:
                fell = fell_now
                next_state = stepped
            record = {
                "vx": next_state.obs["privileged_state"][:, lin_vel][:, 0] / lin_vel_scale,
                "cost": stepped.info["cost"],
                "task_reward": stepped.info["task_reward"],
                "fell": fell.astype(jnp.float32),
                "force": stepped.info["disturbance"],  # as applied (clipped by the env)
                "stood_up": stepped.info.get("stood_up", jnp.zeros_like(stepped.info["cost"])),
                "qpos0": next_state.pipeline_state.qpos[0],  # seed 0, for --video
            }
            return (next_state, fallen), record

        _, records = jax.lax.scan(step, (state, fallen), jnp.arange(num_steps))
        return records

    return rollout


def seed_keys(seed: int, num_seeds: int):
    """(reset keys, force keys), (num_seeds, 2) each: episode s from fold_in(PRNGKey(seed), s)."""
    keys = jax.vmap(lambda s: jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), s)))(
        jnp.arange(num_seeds))
    return keys[:, 0], keys[:, 1]


# ---------------------------------------------------------------------------------------------
# Figures
# ---------------------------------------------------------------------------------------------

COLOURS = ("tab:red", "tab:blue", "tab:green", "tab:orange", "tab:purple", "tab:brown",
           "tab:pink", "tab:gray")


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def draw_tracking(ax, result: dict, runs: list, title: str = "", show_force: bool = True):
    """Commanded vs. actual forward velocity: one curve (mean, 95% CI band) per run of
    `result["runs"]` given, pushes shaded, and for continuous forces the mean |F| (right axis)."""
    time_s = np.asarray(result["time_s"])
    for event_start, event_end in result["force_events_s"]:
        ax.axvspan(event_start, event_end, color="0.85", lw=0, zorder=0)
    ax.axhline(result["command_vx"], color="k", ls="--", lw=1, label="command")
    for i, run in enumerate(runs):
        colour = COLOURS[i % len(COLOURS)]
        curve = run["curve"]
        ax.fill_between(time_s, curve["vx_low"], curve["vx_high"], color=colour, alpha=0.25, lw=0)
        ax.plot(time_s, curve["vx_mean"], color=colour, lw=1.2, label=run["label"])
    ax.set_xlim(0, time_s[-1] if len(time_s) else 1)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("forward velocity (m/s)")
    if title:
        ax.set_title(title, fontsize=10)
    if show_force and not result["force_events_s"] and result["protocol"] != "none":
        twin = ax.twinx()
        for i, run in enumerate(runs):
            twin.plot(time_s, run["curve"]["force_mean_N"], color=COLOURS[i % len(COLOURS)],
                      lw=0.5, alpha=0.4)
        twin.set_ylabel("mean |force| (N), thin", fontsize=8)
        twin.set_ylim(0, 3 * max(1.0, max(max(r["curve"]["force_mean_N"]) for r in runs)))


def draw_fall_bars(ax, runs: list, title: str = ""):
    """Mean falls per episode with 95% CI, grouped by push axis (x, y), one bar per policy."""
    axes_seen = [a for a in ("x", "y") if any(r["axis"] == a for r in runs)]
    labels = list(dict.fromkeys(r["label"] for r in runs))
    width = 0.8 / max(1, len(labels))
    for j, label in enumerate(labels):
        means, errors, positions = [], [], []
        for i, axis_name in enumerate(axes_seen):
            run = next((r for r in runs if r["label"] == label and r["axis"] == axis_name), None)
            if run is None:
                continue
            falls = run["aggregate"]["falls"]
            means.append(falls["mean"])
            # the t interval, drawn clipped at 0 falls
            errors.append((min(falls["ci95"] or 0.0, falls["mean"]), falls["ci95"] or 0.0))
            positions.append(i - 0.4 + width * (j + 0.5))
        ax.bar(positions, means, width, yerr=np.array(errors).T.reshape(2, -1), capsize=4,
               label=label, color=COLOURS[j % len(COLOURS)])
    ax.set_ylim(bottom=0)
    ax.set_xticks(range(len(axes_seen)), [f"push along {a}" for a in axes_seen])
    ax.set_ylabel("falls per episode (mean, 95% CI)")
    if title:
        ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8)


def footer(result: dict) -> str:
    """What drew a figure of result, and on which episodes: its footer line."""
    return (f"evaluate.py at {result.get('commit', 'unknown')}, {result.get('date', '')}: "
            f"{result['seeds']} episodes x {result['episode_s']:g} s, --seed {result['seed']}; "
            f"bands, bars: 95% t-interval over episodes")


def save_figure(fig, path: str, footer_text: Optional[str] = None):
    if footer_text:
        fig.tight_layout(rect=(0, 0.05, 1, 1))
        fig.text(0.01, 0.01, footer_text, fontsize=6, color="0.3")
    else:
        fig.tight_layout()
    fig.savefig(path, dpi=120)
    _pyplot().close(fig)


def swept_forces(result: dict) -> bool:
    """A sudden run at magnitudes other than the paper's 150 N alone (--push-force)."""
    return (result["protocol"] == "sudden"
            and list(result.get("push_force_N", [DEFAULT_PUSH_FORCE])) != [DEFAULT_PUSH_FORCE])


def run_suffix(result: dict, run: dict) -> str:
    """The part of a run's file names after its label: _{axis} (biped), _{magnitude}N (a sudden
    sweep), nothing for one run per policy."""
    suffix = f"_{run['axis']}" if run["axis"] else ""
    if swept_forces(result):
        suffix += f"_{run['push_force_N']:g}N"
    return suffix


# the sweep figure's panels: (aggregate name, title, y label)
SWEEP_PANELS = (("fell", "episodes with a fall", "fraction of episodes"),
                ("time_to_first_fall_s", "time to first fall", "s (no fall: episode length)"),
                ("tracking_error", "tracking error", "|vx - command| (m/s)"),
                ("mean_cost", "cost", "mean cost C per step"))


def draw_sweep(axes, result: dict):
    """Each SWEEP_PANELS metric (mean, 95% CI over seeds) against the push magnitude, one line
    per policy."""
    labels = list(dict.fromkeys(run["label"] for run in result["runs"]))
    for ax, (name, title, unit) in zip(axes, SWEEP_PANELS):
        for i, label in enumerate(labels):
            runs = sorted((r for r in result["runs"] if r["label"] == label),
                          key=lambda r: r["push_force_N"])
            ax.errorbar([r["push_force_N"] for r in runs],
                        [r["aggregate"][name]["mean"] for r in runs],
                        yerr=[r["aggregate"][name]["ci95"] or 0.0 for r in runs], capsize=3,
                        marker="o", color=COLOURS[i % len(COLOURS)], label=label)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("push magnitude (N)")
        ax.set_ylabel(unit, fontsize=8)
        ax.grid(alpha=0.3)


def write_figures(result: dict, out_dir: str) -> list:
    """tracking_{label}[_{axis}][_{magnitude}N].png per run, comparison.png for several
    policies (one magnitude), sweep.png for a sudden run at several magnitudes."""
    plt = _pyplot()
    paths = []
    where = f"{result['terrain']}" + (f" d={result['difficulty']}" if result["terrain"] != "flat"
                                       else "")
    swept = swept_forces(result)
    for run in result["runs"]:
        fig, ax = plt.subplots(figsize=(7, 3.5))
        magnitude = f" {run['push_force_N']:g} N" if swept else ""
        draw_tracking(ax, result, [run], f"{run['label']}: {result['protocol']}{magnitude}"
                      f"{' along ' + run['axis'] if run['axis'] else ''}, {where}, "
                      f"{result['seeds']} seeds")
        ax.legend(fontsize=8, loc="lower left")
        path = os.path.join(out_dir, f"tracking_{file_label(run['label'])}"
                                     f"{run_suffix(result, run)}.png")
        save_figure(fig, path, footer(result))
        paths.append(path)
    if swept and len(result["push_force_N"]) > 1:
        fig, axes = plt.subplots(1, len(SWEEP_PANELS), figsize=(4.0 * len(SWEEP_PANELS), 3.6))
        draw_sweep(axes, result)
        axes[0].legend(fontsize=8)
        fig.suptitle(f"sudden pushes for 0.5 s every 4 s, {where}, {result['seeds']} seeds x "
                     f"{result['episode_s']:g} s (mean, 95% CI over seeds)", fontsize=10)
        path = os.path.join(out_dir, "sweep.png")
        save_figure(fig, path, footer(result))
        paths.append(path)
    elif len(result["policies"]) > 1:
        if result["robot"] == "a1_biped":
            fig, ax = plt.subplots(figsize=(5, 3.5))
            draw_fall_bars(ax, result["runs"], f"biped impulses 100-150 N, {result['seeds']} "
                                               f"seeds x {result['episode_s']:g} s")
        else:
            fig, ax = plt.subplots(figsize=(7, 3.5))
            magnitude = f" {result['push_force_N'][0]:g} N" if swept else ""
            draw_tracking(ax, result, result["runs"], f"{result['protocol']}{magnitude}, "
                                                      f"{where}, {result['seeds']} seeds")
            ax.legend(fontsize=8, loc="lower left")
        path = os.path.join(out_dir, "comparison.png")
        save_figure(fig, path, footer(result))
        paths.append(path)
    return paths


# ---------------------------------------------------------------------------------------------
# Video
# ---------------------------------------------------------------------------------------------


def _mp4_writer(path: str, width: int, height: int, fps: int):
    """A frame sink (send(frame), close()) writing H.264 MP4, or raise RuntimeError saying what
    is missing. imageio-ffmpeg (its own ffmpeg binary) first, then ffmpeg on PATH."""
    try:
        import imageio_ffmpeg

        exe = imageio_ffmpeg.get_ffmpeg_exe()
    except Exception:
        exe = shutil.which("ffmpeg")
    if exe is None:
        raise RuntimeError("no MP4 encoder: pip install imageio-ffmpeg (or put ffmpeg on PATH)")
    process = subprocess.Popen(
        [exe, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24",
         "-s", f"{width}x{height}", "-r", str(fps), "-i", "-", "-an", "-c:v", "libx264",
         "-pix_fmt", "yuv420p", "-movflags", "+faststart", path],
        stdin=subprocess.PIPE)

    class Writer:
        def send(self, frame):
            process.stdin.write(np.ascontiguousarray(frame, np.uint8).tobytes())

        def close(self):
            process.stdin.close()
            if process.wait() != 0:
                raise RuntimeError(f"ffmpeg failed writing {path}")

    return Writer()


def render_video(env, qpos: np.ndarray, force: np.ndarray, path: str, dt: float,
                 fps: int = 25, width: int = 640, height: int = 480):
    """Seed 0's episode with MuJoCo's renderer, a camera tracking the trunk and the applied
    force drawn as a red arrow pointing at it (0.4 m per 100 N). Raises RuntimeError with a
    readable reason when there is no OpenGL backend or encoder."""
    import mujoco

    model = env.mj_model
    try:
        renderer = mujoco.Renderer(model, height, width)
    except Exception as error:
        raise RuntimeError(
            f"no OpenGL backend for MuJoCo's renderer (MUJOCO_GL="
            f"{os.environ.get('MUJOCO_GL', '')!r}: {error}); install EGL (libegl1) or OSMesa "
            f"(libosmesa6) and set MUJOCO_GL=egl or osmesa") from None
    writer = None
    try:
        writer = _mp4_writer(path, width, height, fps)
        data = mujoco.MjData(model)
        camera = mujoco.MjvCamera()
        camera.type = mujoco.mjtCamera.mjCAMERA_TRACKING
        camera.trackbodyid = env.trunk_body_id
        camera.distance, camera.azimuth, camera.elevation = 2.2, 135.0, -20.0
        every = max(1, int(round(1.0 / (fps * dt))))
        for t in range(0, qpos.shape[0], every):
            data.qpos[:] = qpos[t]
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera)
            f = force[t]
            scene = renderer.scene
            if np.linalg.norm(f) > 1.0 and scene.ngeom < scene.maxgeom:
                trunk = data.xpos[env.trunk_body_id]
                geom = scene.geoms[scene.ngeom]
                mujoco.mjv_initGeom(geom, mujoco.mjtGeom.mjGEOM_ARROW, np.zeros(3), np.zeros(3),
                                    np.eye(3).ravel(), np.array([0.9, 0.1, 0.1, 1.0], np.float32))
                mujoco.mjv_connector(geom, mujoco.mjtGeom.mjGEOM_ARROW, 0.02,
                                     trunk - f / 100.0 * 0.4, trunk)
                scene.ngeom += 1
            writer.send(renderer.render())
    finally:
        renderer.close()
        if writer is not None:
            writer.close()


# ---------------------------------------------------------------------------------------------
# main
# ---------------------------------------------------------------------------------------------


def load_inputs(args: Args):
    """Read and cross-check the files: (robot, policies, attackers, labels). UserError on a
    missing, corrupt or mismatched file."""
    policies = []
    for path in args.policy:
        try:
            policies.append(load_policy(path))
        except PolicyFileError as error:
            raise UserError(f"--policy: {error}") from None
    robots = {p.meta["robot"] for p in policies}
    if len(robots) > 1:
        listed = ", ".join(f"{path} ({p.meta['robot']})" for path, p in zip(args.policy, policies))
        raise UserError(f"--policy: policies of different robots cannot be compared in one "
                        f"run: {listed}")
    robot = robots.pop()
    if args.protocol not in ROBOT_PROTOCOLS[robot]:
        raise UserError(f"--protocol: {args.protocol} does not apply to the {robot} policies; "
                        f"choose one of {', '.join(ROBOT_PROTOCOLS[robot])}")
    if robot == "a1_biped" and args.terrain != "flat":
        raise UserError(f"--terrain: the biped task is on flat ground only, got {args.terrain}")
    attackers = []
    for path in args.attacker:
        try:
            attacker = load_attacker(path)
        except PolicyFileError as error:
            raise UserError(f"--attacker: {error}") from None
        if attacker.meta["robot"] != robot:
            raise UserError(f"--attacker: {path} attacks a {attacker.meta['robot']} policy, "
                            f"the policies are {robot}")
        if attacker.output_size != 3:
            raise UserError(f"--attacker: {path} outputs {attacker.output_size} values, not a "
                            f"3-D force")
        attackers.append(attacker)
    if len(attackers) == 1:
        attackers = attackers * len(policies)
    labels = list(args.labels) or default_labels(args.policy)
    return robot, policies, attackers, labels


def check_sizes(env, policies, attackers, args: Args):
    obs_size = env.observation_size["state"][0]
    privileged_size = env.observation_size["privileged_state"][0]
    for path, policy in zip(args.policy, policies):
        if policy.input_size != obs_size or policy.output_size != env.action_size:
            raise UserError(
                f"--policy: {path} maps {policy.input_size} observations to "
                f"{policy.output_size} actions; this {policy.meta['robot']} env has "
                f"{obs_size} observations and {env.action_size} actions")
    for path, attacker in zip(args.attacker, attackers):
        if attacker.input_size != privileged_size:
            raise UserError(f"--attacker: {path} reads {attacker.input_size} privileged "
                            f"observations; this env has {privileged_size} (another terrain "
                            f"or robot version?)")


def to_json(value):
    if isinstance(value, dict):
        return {k: to_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_json(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_json(value.tolist())
    if isinstance(value, (float, np.floating)):
        value = float(value)
        return value if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


def main(args: Args) -> dict:
    """Evaluates; returns the result dict written to metrics.json (with the raw records of each
    run under "records", which the JSON leaves out). Raises UserError for bad input."""
    args = validate(args)
    run_utils.use_compile_cache()
    robot, policies, attackers, labels = load_inputs(args)
    if args.command_vx is None:
        args.command_vx = 1.0 if robot == "aliengo" else 0.0
    check_command((args.command_vx,), AliengoConfig() if robot == "aliengo" else A1BipedConfig(),
                  "--command-vx")
    sudden = args.protocol == "sudden"
    env = make_env(robot, args, max(EVAL_MAX_FORCE, *args.push_force) if sudden
                   else EVAL_MAX_FORCE)
    check_sizes(env, policies, attackers, args)
    os.makedirs(args.out_dir, exist_ok=True)

    num_steps = env.episode_steps
    dt = env.dt
    rollout = make_rollout(env, robot, num_steps)
    reset_keys, force_keys = seed_keys(args.seed, args.seeds)
    axes = ([None] if args.protocol != "biped-impulse"
            else (["x", "y"] if args.axis == "both" else [args.axis]))
    schedule_id = jnp.int32(SCHEDULE_IDS.get(args.protocol, 0))
    # the sudden protocol's magnitudes, each a run per policy (None: the protocol has none)
    magnitudes = list(args.push_force) if sudden else [None]
    swept = sudden and tuple(args.push_force) != (DEFAULT_PUSH_FORCE,)
    print(f"evaluate: {robot}, protocol {args.protocol}, terrain {args.terrain}"
          f"{f' (difficulty {args.difficulty})' if args.terrain != 'flat' else ''}, "
          f"{args.seeds} seeds x {args.episode_s:g} s, command vx {args.command_vx:g} m/s, "
          f"randomise {args.randomise} -> {args.out_dir}", flush=True)

    pushes = force_events(args.protocol, num_steps, dt)
    if args.protocol in ("sudden", "biped-impulse") and not pushes:
        first_push = SUDDEN_PERIOD_S if args.protocol == "sudden" else BIPED_PERIOD_S
        print(f"note: no {args.protocol} push falls inside a {args.episode_s:g} s episode (the "
              f"first comes at {first_push:g} s)", flush=True)
    commit, date = run_utils.commit_and_date()
    result = {
        "commit": commit, "date": date,
        "protocol": args.protocol, "robot": robot, "terrain": args.terrain,
        "difficulty": args.difficulty, "seeds": args.seeds, "seed": args.seed,
        "episode_s": args.episode_s, "control_dt": dt, "command_vx": args.command_vx,
        "randomise": args.randomise, "policies": list(args.policy), "labels": labels,
        "attackers": list(args.attacker),
        "confidence_interval": "95%, Student t over seeds: mean +- t_{0.975, n-1} s / sqrt(n)",
        "after_fall": ("the Aliengo's episode ends at a fall: from that step on it counts as "
                       "stopped (vx 0, task reward 0, cost R_task_max)") if robot == "aliengo"
                      else "the biped runs on after a fall (terminate_on_fall=False); falls "
                           "are counted",
        "time_s": (np.arange(num_steps) + 1) * dt,
        "force_events_s": pushes,
        "time_to_first_fall": ("time_to_first_fall_s: (step of the first fall + 1) x control_dt; "
                               "an episode without a fall counts the episode length (censored "
                               "there: its mean is the mean time to first fall restricted to "
                               "the episode); episodes_without_fall counts those episodes"),
        "runs": [],
    }
    if sudden:
        result["push_force_N"] = magnitudes
    for i, (path, policy, label) in enumerate(zip(args.policy, policies, labels)):
        attacker = attackers[i] if attackers else None
        attacker_arrays = (mlp_arrays(attacker, attacker.meta["max_force"])
                           if attacker is not None else None)
        for axis_name, magnitude in [(a, m) for a in axes for m in magnitudes]:
            started = time.time()
            at_magnitude = magnitude is not None and magnitude != SUDDEN_FORCE
            records = rollout(mlp_arrays(policy), attacker_arrays,
                              jnp.int32(SUDDEN_AT_MAGNITUDE_ID) if at_magnitude else schedule_id,
                              jnp.int32(AXIS_IDS.get(axis_name, 0)), reset_keys, force_keys,
                              jnp.float32(magnitude if at_magnitude else SUDDEN_FORCE))
            records = jax.device_get(records)
            elapsed = time.time() - started
            per_seed, vx = episode_metrics(records, args.command_vx, dt, env.R_task_max,
                                           stop_at_fall=robot == "aliengo")
            mean, low, high = curve_interval(vx)
            aggregate = {name: confidence_interval(v) for name, v in per_seed.items()}
            run = {
                "label": label, "policy": path, "axis": axis_name,
                "attacker": args.attacker[min(i, len(args.attacker) - 1)] if attacker else None,
                "iteration": policy.meta.get("iteration"), "variant": policy.meta.get("variant"),
                "per_seed": per_seed, "aggregate": aggregate,
                "episodes_without_fall": int(args.seeds - per_seed["fell"].sum()),
                "curve": {"vx_mean": mean, "vx_low": low, "vx_high": high,
                          "force_mean_N": np.linalg.norm(records["force"], axis=-1).mean(1)},
                "wall_s": elapsed, "records": records,
            }
            if sudden:
                run["push_force_N"] = magnitude
            first = not result["runs"]
            result["runs"].append(run)
            a = aggregate
            ci = a["mean_vx"]["ci95"]
            print(f"  {label}{' along ' + axis_name if axis_name else ''}"
                  f"{f' at {magnitude:g} N' if swept else ''}: "
                  f"{args.seeds} episodes in {elapsed:.1f} s{' (with compile)' if first else ''}"
                  f"; vx {a['mean_vx']['mean']:.3f}"
                  f"{f' +- {ci:.3f}' if ci is not None else ''} m/s, tracking error "
                  f"{a['tracking_error']['mean']:.3f}, fell {int(per_seed['fell'].sum())}/"
                  f"{args.seeds}, falls/episode {a['falls']['mean']:.2f}, cost "
                  f"{a['mean_cost']['mean']:.3f}", flush=True)

    json_path = os.path.join(args.out_dir, "metrics.json")
    with open(json_path, "w") as f:
        json.dump(to_json({k: v for k, v in result.items() if k != "runs"}
                          | {"runs": [{k: v for k, v in r.items() if k != "records"}
                                      for r in result["runs"]]}), f, indent=1)
    paths = [json_path] + write_figures(result, args.out_dir)
    if args.video:
        for run in result["runs"]:
            video_path = os.path.join(args.out_dir, f"video_{file_label(run['label'])}"
                                                    f"{run_suffix(result, run)}.mp4")
            try:
                render_video(env, run["records"]["qpos0"], run["records"]["force"][:, 0],
                             video_path, dt)
                paths.append(video_path)
            except RuntimeError as error:
                print(f"video: not written: {error}", file=sys.stderr, flush=True)
                break
    print("wrote " + ", ".join(paths), flush=True)
    result["paths"] = paths
    return result


def cli(argv: Optional[list[str]] = None, args: Optional[Args] = None) -> int:
    """The command line: evaluates the flags in argv (default sys.argv[1:]; or args, already
    parsed) and returns the exit code, 0, or 2 after one stderr line `error: ...`."""
    args = parse(argv) if args is None else args
    try:
        main(args)
    except UserError as error:
        return refused(error)
    return 0


if __name__ == "__main__":
    sys.exit(cli(args=ARGS))
