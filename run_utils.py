"""The plumbing of a training or attack run that is not the algorithm.

hinf_ppo_aliengo.py, hinf_ppo_a1_biped.py and attack_disturber.py each hold their algorithm
inline (env wrapper, networks, rollout, losses, update, logging), as cleanRL's scripts do; what
they share and what a reader of the method can skip lives here, as in cleanRL's cleanrl_utils:

- the command line's error convention (UserError: one `error:` line, exit code 2) and flag checks;
- devices: the multi-host join, the mesh the environments are split over, sharding helpers;
- files: npz checkpoints and policy files (plain arrays and a JSON string; never pickle),
  written atomically, resuming a run with the settings it was started with, and the check that
  an output path can be written before any work;
- signals: Ctrl-C / SIGTERM stop a run at once while it compiles and cleanly after that;
- the training loop around a jitted step: logging, checkpoints, the NaN stop.

JAX is imported inside the functions that need it, so that the command line's checks answer
without loading it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import json
import math
import os
import shlex
import signal
import sys
import threading
import time
import zipfile
from typing import Callable, Iterable, Optional

import numpy as np

# ---------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------


class UserError(Exception):
    """A bad flag or file: reported as one line, exit code 2, no traceback."""


class SaveError(Exception):
    """An output could not be written (a full disk, a read-only or over-quota folder): one
    line naming the file and the last good checkpoint, exit code 3. The partial file is
    deleted; the run's folder keeps its last complete checkpoint, policy and log."""


def commit_and_date() -> tuple[str, str]:
    """The checkout's short commit ('+changes' for uncommitted changes to tracked files;
    'unknown' outside git) and the date, UTC: what a figure's footer and a results file say
    they came from."""
    import subprocess

    def git(*command):
        try:
            return subprocess.run(["git", *command], cwd=os.path.dirname(os.path.abspath(
                __file__)), capture_output=True, text=True, timeout=30).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""

    commit = git("rev-parse", "--short", "HEAD") or "unknown"
    if commit != "unknown" and git("status", "--porcelain", "--untracked-files=no"):
        commit += "+changes"
    return commit, time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())


SEED_LIMIT = 2**32  # every program's seeds: [0, 2^32), what evaluate.py and sim2sim.py took


def flag(name: str) -> str:
    """The command-line spelling of an Args field: learning_rate -> --learning-rate."""
    return "--" + name.replace("_", "-")


def check_finite(args) -> None:
    """Every float field of a dataclass is finite (nan and inf pass every comparison)."""
    for field in dataclasses.fields(args):
        value = getattr(args, field.name)
        if isinstance(value, float) and not math.isfinite(value):
            raise UserError(f"{flag(field.name)}: must be a finite number, got {value}")


def check_bounds(args, names: Iterable[str], low: float, high: float = math.inf,
                 low_open: bool = False, high_open: bool = False) -> None:
    """Each named field lies in [low, high] (an open end excludes its bound)."""
    for name in names:
        value = getattr(args, name)
        if value is None:
            continue
        too_low = value <= low if low_open else value < low
        too_high = value >= high if high_open else value > high
        if too_low or too_high:
            interval = (f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
                        if math.isfinite(high) else f"{'>' if low_open else '>='} {low:g}")
            raise UserError(f"{flag(name)}: must be {'in ' if math.isfinite(high) else ''}"
                            f"{interval}, got {value}")


def check_choice(value: str, choices: Iterable[str], name: str, what: str) -> None:
    choices = tuple(choices)
    if value not in choices:
        raise UserError(f"{flag(name)}: unknown {what} {value!r}; choose one of "
                        f"{', '.join(choices)}")


def check_layers(args, names: Iterable[str]) -> None:
    for name in names:
        widths = getattr(args, name)
        if not widths or min(widths) < 1:
            raise UserError(f"{flag(name)}: needs one or more layer widths >= 1, got {widths}")


def check_warp(terrain: Optional[str] = None) -> None:
    """What --impl warp needs: warp-lang installed, and a floor Warp runs (terrain None: the
    program has no terrain flag)."""
    try:
        import warp  # noqa: F401
    except ImportError:
        raise UserError("--impl warp: needs warp-lang "
                        "(pip install -r requirements-warp.txt)") from None
    if terrain == "curriculum":  # restart_states indexes every leaf of the pool
        raise UserError("--impl warp: does not run with --terrain curriculum yet (Warp's "
                        "contact buffer has no env axis); choose flat or one tile type")


def check_seed(value: int, name: str = "seed") -> None:
    """One seed rule in every program: [0, 2^32). A negative training seed made runs that
    evaluate.py refused, and 2^64 overflowed inside JAX after args.json was written."""
    if not 0 <= value < SEED_LIMIT:
        raise UserError(f"{flag(name)}: must be in [0, 2^32), got {value}")


def check_run_name(run_name: str, option: str = "--run-name") -> None:
    """A run (or experiment) name is one folder under runs/ and a part of log lines: not empty,
    no path separators, not . or .., printable (a newline splits a line) and UTF-8 text (bytes
    that are not arrive as surrogates, which failed at the first print). option: the flag the
    name came from, for the message (--exp-name for a default run name)."""
    shown = ascii(run_name)
    if (not run_name or run_name in (".", "..") or "/" in run_name or "\\" in run_name
            or "\0" in run_name):
        raise UserError(f"{option}: must be one folder name under runs/, got {shown}")
    try:
        size = len(run_name.encode("utf-8"))
    except UnicodeEncodeError:
        raise UserError(f"{option}: is not valid UTF-8 text, got {shown}") from None
    if not run_name.isprintable():
        raise UserError(f"{option}: must be printable (no newline, tab or control "
                        f"characters), got {shown}")
    if size > 200:
        raise UserError(f"{option}: too long ({size} bytes; at most 200)")


def check_names(args, derived_run_name: Callable[[], str]) -> None:
    """--exp-name, then --run-name (derived_run_name() where none was given), each error
    naming the flag the user gave."""
    check_run_name(args.exp_name, "--exp-name")
    option = "--run-name" if args.run_name is not None else "--exp-name"
    if args.run_name is None:
        args.run_name = derived_run_name()
    check_run_name(args.run_name, option)


def check_processes(args) -> None:
    """The multi-host flags, complete and consistent before any work: --num-processes or
    --process-id without a coordinator ran as one process, silently."""
    process_settings(args.coordinator_address, args.num_processes, args.process_id)


def process_settings(coordinator_address: Optional[str], num_processes: Optional[int],
                     process_id: Optional[int]):
    """(address, num_processes, process_id), each falling back to $JAX_COORDINATOR_ADDRESS,
    $JAX_NUM_PROCESSES, $JAX_PROCESS_ID; None without a coordinator. UserError where they
    do not make a whole."""
    address = coordinator_address or os.environ.get("JAX_COORDINATOR_ADDRESS")
    if address is None:
        for name, value in (("num_processes", num_processes), ("process_id", process_id)):
            if value is not None:
                raise UserError(f"{flag(name)}: needs --coordinator-address (or "
                                "$JAX_COORDINATOR_ADDRESS), the host:port of process 0")
        return None
    try:
        num_processes = num_processes or int(os.environ.get("JAX_NUM_PROCESSES", "0"))
        if process_id is None:
            process_id = int(os.environ.get("JAX_PROCESS_ID", "-1"))
    except ValueError:
        raise UserError("$JAX_NUM_PROCESSES and $JAX_PROCESS_ID must be integers") from None
    if num_processes < 1 or not 0 <= process_id < num_processes:
        raise UserError("--coordinator-address needs --num-processes >= 1 and --process-id in "
                        f"[0, num_processes), got {num_processes} and {process_id}")
    return address, num_processes, process_id


def check_episode_length(args, name: str, control_dt: float) -> None:
    """An episode of at least one control step (0.001 s made episodes of zero steps)."""
    value = getattr(args, name)
    if not value >= control_dt:
        raise UserError(f"{flag(name)}: must be at least one control step ({control_dt:g} s), "
                        f"got {value}")


def check_command(command, config, option: str) -> None:
    """A velocity command (vx, vy, yaw rate; trailing entries may be left out) inside the
    ranges the env draws its commands from: a policy never saw anything else, and 100 m/s
    is no command a robot can follow."""
    ranges = (("vx", config.lin_vel_x, "m/s"), ("vy", config.lin_vel_y, "m/s"),
              ("yaw rate", config.ang_vel_yaw, "rad/s"))
    for value, (what, (low, high), unit) in zip(command, ranges):
        if not low <= value <= high:
            raise UserError(f"{option}: {what} {value:g} {unit} is outside the env's command "
                            f"range [{low:g}, {high:g}] {unit}")


def check_training_flags(args, disturbers: Iterable[str]) -> None:
    """What both training scripts check first: every float finite, the seed, the multi-host
    flags, the disturber's name, and the bounds of the flags they share."""
    check_finite(args)
    check_seed(args.seed)
    check_processes(args)
    check_choice(args.disturber, disturbers, "disturber", "disturber")
    check_bounds(args, ("eta",), 0.0, low_open=True)
    check_bounds(args, ("max_force", "lambda_init", "alpha", "ent_coef", "vf_coef",
                        "disturber_ent_coef", "desired_kl", "eta_min_force_norm", "num_devices"),
                 0.0)
    if args.disturber != "none" and args.max_force == 0:
        raise UserError(f"--max-force: is 0 with --disturber {args.disturber}; "
                        "use --disturber none")
    if not args.lambda_max >= args.lambda_init:
        raise UserError(f"--lambda-max: must be >= --lambda-init ({args.lambda_init}), "
                        f"got {args.lambda_max}")
    check_bounds(args, ("gamma", "gae_lambda", "hinf_gae_lambda"), 0.0, 1.0)
    # the absorbing fall's cost-to-go is C_max / (1 - gamma_2)
    check_bounds(args, ("cost_gamma",), 0.0, 1.0, high_open=True)
    check_bounds(args, ("learning_rate", "disturber_learning_rate", "cost_critic_learning_rate",
                        "clip_coef", "init_action_std", "disturber_init_std",
                        "episode_length_s", "max_grad_norm"), 0.0, low_open=True)


def check_schedule_flags(args, action_std: bool = False) -> None:
    """The counts of a training run, and the schedules fixed when it starts (so that --resume
    with more --iterations keeps them): the force curriculum's horizon and, with action_std,
    the action std cap's (first, last) iterations."""
    if args.force_curriculum_iterations is None:
        args.force_curriculum_iterations = args.iterations
    check_bounds(args, ("num_envs", "rollout_length", "iterations", "update_epochs",
                        "num_minibatches", "log_every", "save_every",
                        "force_curriculum_iterations"), 1)
    if action_std and args.final_action_std is not None:
        if args.action_std_schedule is None:
            args.action_std_schedule = (args.iterations // 2, args.iterations * 7 // 10)
        first, last = args.action_std_schedule
        if not 0 <= first <= last:
            raise UserError(f"--action-std-schedule: needs 0 <= first <= last, got {first} {last}")
    elif action_std and args.action_std_schedule is not None:
        raise UserError("--action-std-schedule: sets when the bound of --final-action-std "
                        "falls; give --final-action-std too")
    if args.rollout_length % args.num_minibatches:  # a minibatch = T / M steps of every env
        raise UserError(f"--num-minibatches: {args.num_minibatches} does not divide "
                        f"--rollout-length {args.rollout_length}")


def check_training_names(args) -> None:
    """check_names with a training run's default name, {exp_name}__{variant}__{seed}__{time}."""
    variant = args.variant or f"{args.disturber}{'-hinf' if args.hinf_loss else ''}"
    check_names(args, lambda: f"{args.exp_name}__{variant}__{args.seed}__{int(time.time())}")


def check_variant(args, variants: dict, fields: tuple, given: Iterable[str] = ()) -> None:
    """--variant sets fields (variants[name], in order); a field given another value is a
    contradiction, refused rather than silently overridden. given: the fields the command line
    named (run_cli finds them); in-process callers are checked against the dataclass defaults,
    so there only a value other than the default can be told from one not given."""
    check_choice(args.variant, variants, "variant", "variant")
    defaults = type(args)()

    def shown(value):
        return {True: "on", False: "off"}.get(value, value)

    for name, value in zip(fields, variants[args.variant]):
        chosen = getattr(args, name)
        if chosen != value and (name in given or chosen != getattr(defaults, name)):
            raise UserError(f"{flag(name)}: {shown(chosen)} contradicts --variant "
                            f"{args.variant}, which sets it {shown(value)}; give one of the two")
        setattr(args, name, value)


def fields_given(args_type, argv: Optional[list[str]], parsed, names: Iterable[str]) -> set:
    """Which of the fields names the command line sets: argv parsed again with those
    defaults changed (a string to a value no flag gives, a bool flipped); a field that keeps
    its value was given. parsed: argv parsed with the usual defaults."""
    import tyro

    names = tuple(names)
    defaults = args_type()
    changed = {name: (not getattr(defaults, name)) if isinstance(getattr(defaults, name), bool)
               else "\0not given" for name in names}
    moved = tyro.cli(args_type, args=argv, default=dataclasses.replace(defaults, **changed))
    return {name for name in names if getattr(parsed, name) == getattr(moved, name)}


def description(doc: str) -> str:
    """A module docstring's first paragraph, whole, as one line: the --help description."""
    return " ".join(doc.strip().split("\n\n")[0].split())


def join_help_lines(text: str) -> str:
    """A field docstring's lines joined into paragraphs (blank lines kept). tyro 1.0 removes
    single line breaks before it dedents, so an indented continuation line kept its break and
    --help wrapped raggedly at the source's line ends."""
    paragraphs = text.split("\n\n")
    return "\n\n".join(" ".join(paragraph.split()) for paragraph in paragraphs).strip()


def parse_flags(args_type, argv: Optional[list[str]] = None, **kwargs):
    """tyro.cli(args_type, args=argv, **kwargs), its help text with whole lines."""
    import tyro
    from tyro import _strings

    _strings.remove_single_line_breaks = join_help_lines  # read by tyro's docstring parser
    return tyro.cli(args_type, args=argv, **kwargs)


def run_cli(main: Callable, args_type, argv: Optional[list[str]] = None,
            variants: Optional[tuple[dict, tuple]] = None) -> int:
    """Parses argv (default sys.argv[1:]) into args_type with tyro and runs main(args). A
    UserError is one stderr line and exit code 2; a FloatingPointError (the NaN stop) one line
    and exit code 1; a SaveError (an output that could not be written) one line and exit code
    3. tyro's own parse errors keep tyro's format, with exit code 2. variants: (VARIANTS, the
    fields a variant sets), for check_variant with the fields argv names.

    With --resume, argv is parsed again with the checkpoint's arguments as the defaults, so
    that a flag not given keeps the checkpoint's value: `--resume FILE` alone continues the run
    to its own --iterations (parsed against the script's defaults, it went on to 5000)."""
    import tyro

    args = parse_flags(args_type, argv)
    try:
        if variants is not None and args.variant is not None:
            check_variant(dataclasses.replace(args), *variants,
                          given=fields_given(args_type, argv, args, variants[1]))
        if getattr(args, "resume", None):
            stored = read_checkpoint_args(args.resume, args_type)
            args = tyro.cli(args_type, args=argv,
                            default=dataclasses.replace(stored, resume=args.resume))
        main(args)
    except UserError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except FloatingPointError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    except SaveError as error:
        print(f"error: {error}", file=sys.stderr)
        return 3
    return 0


# ---------------------------------------------------------------------------------------------
# Devices: data parallel. A train step is written for the whole batch of environments; the env
# axis is split over a mesh of devices and XLA partitions the program (every mean over the batch
# becomes an all-reduce). Parameters are replicated, so every device holds the same values after
# every update.
# ---------------------------------------------------------------------------------------------


COMPILE_CACHE_SWITCH = "HINF_LOCO_COMPILE_CACHE"  # 0: no persistent compilation cache


def compile_cache_folder() -> str:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "hinf-loco", "jax")


def use_compile_cache() -> Optional[str]:
    """JAX's persistent compilation cache for every program, in compile_cache_folder(): a
    second start of the same size loads its compiles instead of recompiling them (measured in
    docs/reference.md). $HINF_LOCO_COMPILE_CACHE=0 turns it off; a folder already chosen
    ($JAX_COMPILATION_CACHE_DIR, the tests' .jax_cache/) is kept. Returns the folder in use."""
    import jax

    folder = jax.config.jax_compilation_cache_dir
    if folder or os.environ.get(COMPILE_CACHE_SWITCH, "1") == "0":
        return folder or None
    folder = compile_cache_folder()
    jax.config.update("jax_compilation_cache_dir", folder)
    return folder


def connect_processes(coordinator_address: Optional[str], num_processes: Optional[int],
                      process_id: Optional[int]) -> None:
    """Multi-host: join the other processes (one per host) before any other JAX call. Each
    argument falls back to $JAX_COORDINATOR_ADDRESS, $JAX_NUM_PROCESSES, $JAX_PROCESS_ID."""
    import jax

    settings = process_settings(coordinator_address, num_processes, process_id)
    if settings is None:
        return
    address, num_processes, process_id = settings
    jax.distributed.initialize(coordinator_address=address, num_processes=num_processes,
                               process_id=process_id)


def make_mesh(num_devices: int, num_envs: int, impl: str = "jax"):
    """The first num_devices devices (0: all, of every process) as one "envs" axis."""
    import jax
    from jax.sharding import Mesh

    devices = jax.devices()  # every process's devices, in the same order on all of them
    count = num_devices or len(devices)
    if count > len(devices):
        raise UserError(f"--num-devices: {count} requested, {len(devices)} available")
    if num_envs % count:
        raise UserError(f"--num-envs: {num_envs} does not split over {count} devices")
    if impl == "warp" and count > 1:  # Warp's shared contact buffer has no env axis
        raise UserError(f"--impl warp: runs on one device for now ({count} requested); "
                        "add --num-devices 1")
    return Mesh(np.array(devices[:count]), ("envs",))


def free_memory(device) -> tuple[int, str]:
    """(bytes free, where) for a run's arrays: the device's free memory on an accelerator,
    else the host's MemAvailable."""
    stats = device.memory_stats() if device.platform != "cpu" else None
    if stats and "bytes_limit" in stats:
        return stats["bytes_limit"] - stats.get("bytes_in_use", 0), f"on {device.device_kind}"
    with open("/proc/meminfo") as f:
        for line in f:
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024, "in host memory"
    return math.inf, "in host memory"


def check_memory(devices, num_envs: int, rollout_length: int, floats_per_step: int) -> None:
    """Refuses a run whose rollout cannot fit, before any env is built: --num-envs 1e8 hung at
    0% CPU for 10 minutes. The estimate is a lower bound, the rollout's float32 buffers alone
    (num_envs x rollout_length x floats_per_step, each of the devices holding its share); XLA
    needs them and more, so a refused run could never have run."""
    devices = list(devices)
    estimate = 4 * num_envs * rollout_length * floats_per_step / len(devices)
    free, where = free_memory(devices[0])
    if estimate > free:
        raise UserError(f"--num-envs: {num_envs} envs x {rollout_length} steps need at least "
                        f"{estimate / 2**30:,.1f} GiB per device for the rollout alone; "
                        f"{free / 2**30:,.1f} GiB is free {where}")


def state_sharding(state_shapes, mesh, per_env: Iterable[str]):
    """The layout of a run's state (a flax struct): the fields named in per_env (the env
    states, the episode sums) split on their first axis, everything else (networks,
    optimisers, normalisers, eta, lambda, rng) replicated."""
    import jax
    from jax.sharding import NamedSharding, PartitionSpec

    split = NamedSharding(mesh, PartitionSpec("envs"))
    replicated = NamedSharding(mesh, PartitionSpec())
    sharding = jax.tree.map(lambda _: replicated, state_shapes)
    return sharding.replace(**{name: jax.tree.map(lambda _: split, getattr(state_shapes, name))
                               for name in per_env})


def replicated_like(sharding):
    """The replicated layout on the mesh of a state's sharding (for the metrics)."""
    import jax
    from jax.sharding import NamedSharding, PartitionSpec

    return NamedSharding(jax.tree.leaves(sharding)[0].mesh, PartitionSpec())


def to_devices(tree, sharding):
    """Host arrays -> arrays laid out by sharding (each process builds only its own shards)."""
    import jax

    def put(x, s):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, s, lambda index: x[index])
    return jax.tree.map(put, tree, sharding)


def to_host(tree):
    """Arrays -> numpy, whole (with several processes, gathered from all of them)."""
    import jax
    from jax.experimental import multihost_utils

    if jax.process_count() > 1:
        return multihost_utils.process_allgather(tree, tiled=True)
    return jax.device_get(tree)


def is_main_process() -> bool:
    """The process that prints and writes files."""
    import jax

    return jax.process_index() == 0


# ---------------------------------------------------------------------------------------------
# Files: npz checkpoints and policies
# ---------------------------------------------------------------------------------------------


def flatten_with_names(tree) -> dict:
    """{"['actor']['params']...": array} for every leaf, the names the files store."""
    import jax

    return {jax.tree_util.keystr(path): np.asarray(leaf)
            for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]}


TEMPORARY_MARK = ".tmp-"  # in a temporary file's name: {path}.tmp-{pid}
NPZ_MAX_ENTRIES = 4096  # a checkpoint holds a few hundred arrays
NPY_HEADER_BYTES = 4096  # an entry's .npy header, at most, beyond its data


def write_atomically(path: str, write: Callable) -> None:
    """write(f) into a temporary file of this process (two processes on one folder wrote the
    same one), flushed to disk, then renamed over path: a kill at any instant leaves the old
    file or the new one, whole. On any error (a full disk, a signal) the partial file is
    deleted and the error raised with path as its filename."""
    tmp = path + TEMPORARY_MARK + str(os.getpid())
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as error:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        if isinstance(error, OSError) and error.filename is None:
            error.filename = path
        raise


def remove_temporaries(folder: str) -> list[str]:
    """Deletes the temporary files a killed process left in folder (this code's
    *.tmp-{pid}, and the earlier code's *.tmp.npz); called with the folder's lock held, so
    no other process is writing them. Returns their names."""
    left = sorted(name for name in os.listdir(folder)
                  if TEMPORARY_MARK in name or name.endswith(".tmp.npz"))
    for name in left:
        with contextlib.suppress(OSError):
            os.remove(os.path.join(folder, name))
    return left


def write_npz(path: str, arrays: dict, meta: Optional[dict] = None):
    """Plain arrays (and meta as a JSON string in "__meta__") in one .npz, no pickle, written
    atomically (write_atomically). Only the main process writes."""
    if not is_main_process():
        return
    if meta is not None:
        arrays = {**arrays, "__meta__": np.array(json.dumps(meta))}
    write_atomically(path, lambda f: np.savez(f, **arrays))


def npz_directory(path: str, what: str, kind: str = "checkpoint",
                  error: type = UserError) -> dict:
    """{entry name: declared bytes} from an .npz's zip directory, nothing decompressed; a
    file with more than NPZ_MAX_ENTRIES entries is refused (error(message), message starting
    with what)."""
    if not os.path.isfile(path):
        raise error(f"{what}: no {kind} at {path}")
    try:
        with zipfile.ZipFile(path) as archive:
            infos = archive.infolist()
    except (zipfile.BadZipFile, OSError, ValueError):
        raise error(f"{what}: {path} is not a {kind} written by this script") from None
    if len(infos) > NPZ_MAX_ENTRIES:
        raise error(f"{what}: {path} has {len(infos)} entries (at most {NPZ_MAX_ENTRIES}); "
                    f"not a {kind} written by this script")
    return {info.filename.removesuffix(".npy"): info.file_size for info in infos}


def read_npz(path: str, what: str = "--resume", names: Optional[Iterable[str]] = None,
             max_bytes: Optional[dict] = None) -> dict:
    """The entries names (default all) of the .npz at path, each read once; names it lacks are
    left out. max_bytes: {name: the most data bytes its entry may declare}; a larger one (a
    zip bomb: 2 GiB of zeros in a 2 MB file) is refused before it is decompressed. Entries
    not asked for are never read."""
    directory = npz_directory(path, what)
    names = list(directory) if names is None else [n for n in names if n in directory]
    for name in names:
        limit = (max_bytes or {}).get(name)
        if limit is not None and directory[name] > limit + NPY_HEADER_BYTES:
            raise UserError(f"{what}: {path}: entry {name!r} declares {directory[name]:,} bytes, "
                            f"more than its expected {limit:,}; not a checkpoint of this run")
    try:
        with np.load(path, allow_pickle=False) as data:
            return {name: data[name] for name in names}
    except Exception:  # a truncated or foreign file
        raise UserError(f"{what}: {path} is not a checkpoint written by this script") from None


def write_policy(path: str, networks: dict, obs_stats, meta: dict):
    """A policy file: every leaf of each network ({name: its numpy parameters}) as name + its
    path, the actor observation's normaliser as obs_mean and obs_var, meta as "__meta__"."""
    arrays = {f"{name}{key}": value for name, params in networks.items()
              for key, value in flatten_with_names(params).items()}
    arrays.update(obs_mean=np.asarray(obs_stats.mean), obs_var=np.asarray(obs_stats.var))
    write_npz(path, arrays, meta)


def policy_meta(script_file: str, robot: str, iteration: int, args, env) -> dict:
    """What every policy file's "__meta__" says, so a reader runs the actor without the script
    (envs/policy.py): its sizes, observation layout, action scale, control step and variant."""
    from envs.policy import NORMALISER_CLIP, observation_layout
    return {
        "script": os.path.basename(script_file), "robot": robot, "iteration": iteration,
        "actor_hidden": list(args.actor_hidden), "activation": "elu",
        "obs_size": int(env.observation_size["state"][0]), "action_size": env.action_size,
        "history_length": env.config.history_length, "action_scale": env.config.action_scale,
        "layout": observation_layout(robot, env.config.history_length),
        "control_dt": env.dt, "normaliser_clip": NORMALISER_CLIP,
        "variant": args.variant, "disturber": args.disturber, "hinf_loss": args.hinf_loss,
    }


def all_finite(tree):
    """A scalar bool: no leaf of tree holds a NaN or an inf (the training loop's stop)."""
    import jax
    import jax.numpy as jnp
    finite = jnp.array(True)
    for leaf in jax.tree.leaves(tree):
        finite &= jnp.all(jnp.isfinite(leaf))
    return finite


ARGS_MAX_BYTES = 1 << 20  # the JSON of a run's arguments, a few kB


def save_checkpoint(path: str, state, args):
    """Everything needed to resume (every leaf of the run's state, by name), with the run's
    arguments as a JSON string in "__args__"."""
    arrays = {checkpoint_key(name): value
              for name, value in flatten_with_names(to_host(state)).items()}
    arrays["__args__"] = np.array(json.dumps(dataclasses.asdict(args)))
    write_npz(path, arrays)


# A state field's name -> its name in checkpoint files, which keep the names they were written
# with when a field is renamed (TrainState.lagrange_lambda was "lam").
CHECKPOINT_KEYS = {".lagrange_lambda": ".lam"}


def checkpoint_key(name: str) -> str:
    return CHECKPOINT_KEYS.get(name, name)


def load_checkpoint(path: str, template):
    """The template's leaves from a checkpoint as numpy arrays, every name and shape checked;
    only those entries are read, each bounded by its leaf's size."""
    import jax

    paths, treedef = jax.tree_util.tree_flatten_with_path(template)
    names = [checkpoint_key(jax.tree_util.keystr(key_path)) for key_path, _ in paths]
    stored = read_npz(path, names=names, max_bytes={
        name: 8 * math.prod(np.shape(leaf)) for name, (_, leaf) in zip(names, paths)})
    leaves = []
    for name, (_, leaf) in zip(names, paths):
        if name not in stored or stored[name].shape != np.shape(leaf):
            raise UserError(f"--resume: {path} does not match this run's configuration "
                            f"(entry {name!r} missing or of another shape)")
        value = stored[name]
        if value.dtype.kind not in "biuf" or (value.dtype.kind == "f"
                                               and not np.all(np.isfinite(value))):
            raise UserError(f"--resume: {path}: entry {name!r} is not finite numbers")
        leaves.append(np.asarray(value, dtype=leaf.dtype))
    return jax.tree_util.tree_unflatten(treedef, leaves)


def read_checkpoint_args(path: str, args_type):
    """The Args a checkpoint's run was started with (lists back to tuples); only its
    "__args__" entry is read."""
    stored = read_npz(path, names=["__args__"], max_bytes={"__args__": ARGS_MAX_BYTES})
    try:
        values = json.loads(str(stored["__args__"]))
        return args_type(**{k: tuple(v) if isinstance(v, list) else v
                            for k, v in values.items()})
    except Exception:
        raise UserError(f"--resume: {path} is not a checkpoint written by this script") from None


def checkpoint_iteration(path: str, iterations: int) -> Optional[int]:
    """The iteration a checkpoint holds, checked in [0, iterations] (its run's --iterations);
    None for a file without one (load_checkpoint then refuses it)."""
    stored = read_npz(path, names=[".iteration"], max_bytes={".iteration": 8})
    if ".iteration" not in stored:
        return None
    value = stored[".iteration"]
    if value.shape != () or value.dtype.kind not in "iu" or not 0 <= int(value) <= iterations:
        raise UserError(f"--resume: {path}: its iteration {value.tolist()} is not in [0, "
                        f"{iterations}] (its run's --iterations); not a checkpoint of this run")
    return int(value)


def resumed_args(args, args_type, changeable: Iterable[str]):
    """The checkpoint's run, continued: its arguments, with only the fields in changeable
    (for example iterations, devices) taken from this command line. Any other flag set here to
    a value that differs from both its default and the checkpoint's is an error rather than
    silently ignored: a resumed run keeps the settings it was trained with. --iterations below
    the checkpoint's iteration is refused (it reported the run done, with nothing written)."""
    changeable = set(changeable) | {"resume"}
    stored = read_checkpoint_args(args.resume, args_type)
    defaults = args_type()
    for field in dataclasses.fields(args):
        name = field.name
        given, default, kept = getattr(args, name), getattr(defaults, name), getattr(stored, name)
        if name not in changeable and given != default and given != kept:
            raise UserError(
                f"--resume: {flag(name)} {given} differs from the checkpoint's {kept}; a resumed "
                f"run keeps its settings (only {', '.join(flag(n) for n in sorted(changeable))}"
                " may change): start a new run to change it")
    resumed = dataclasses.replace(stored, **{name: getattr(args, name) for name in changeable})
    iteration = checkpoint_iteration(args.resume, stored.iterations)
    if iteration is not None and isinstance(resumed.iterations, int) and (
            resumed.iterations < iteration):
        raise UserError(f"--iterations: {resumed.iterations} is below the checkpoint's "
                        f"iteration {iteration}; give {iteration} or more")
    return resumed


# ---------------------------------------------------------------------------------------------
# Run folders: one run each, held by a lock while it runs
# ---------------------------------------------------------------------------------------------

LOCK_NAME = ".lock"
RUN_OUTPUTS = ("checkpoint.npz", "policy.npz", "attacker.npz")


def held_run(run_dir: str) -> Optional[str]:
    """The file that shows a run worked in run_dir, or None (an args.json alone is a run that
    stopped before its first iteration: nothing of it is lost by starting again)."""
    for name in RUN_OUTPUTS:
        if os.path.isfile(os.path.join(run_dir, name)):
            return name
    log = os.path.join(run_dir, "metrics.jsonl")
    return "metrics.jsonl" if os.path.isfile(log) and os.path.getsize(log) > 0 else None


def take_lock(run_dir: str, option: str, report: Callable) -> int:
    """An exclusive flock on run_dir/.lock, which holds the owner's pid. The kernel drops the
    lock when its process dies, however it dies, so a pid left in the file by a killed run is
    recognised (the lock is free) and taken over; a live owner's lock refuses this process."""
    path = os.path.join(run_dir, LOCK_NAME)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        owner = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
        os.close(fd)
        raise UserError(f"{option}: {run_dir} is in use by process {owner} (it holds {path}); "
                        "wait for it to end or choose another --run-name") from None
    previous = os.pread(fd, 32, 0).decode(errors="replace").strip()
    if previous:
        report(f"note: {path} was left by process {previous}, which no longer runs; taken over",
               flush=True)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    except OSError:
        release_lock(fd)
        raise
    return fd


def release_lock(fd: int) -> None:
    """Empties the lock file (a clean end leaves no pid) and unlocks it. The file stays: one
    deleted while another process waits on it would let two processes hold two locks."""
    with contextlib.suppress(OSError):
        os.ftruncate(fd, 0)
    fcntl.flock(fd, fcntl.LOCK_UN)
    os.close(fd)


@contextlib.contextmanager
def run_folder(args, resume: Optional[str] = None, start_over: bool = False,
               report: Callable = print):
    """The run's folder, locked for the with block: runs/{args.run_name} for a new run, the
    checkpoint's own folder on --resume (from anywhere). A new run is refused a folder that
    holds a run (held_run) unless start_over, which moves that folder aside to
    {folder}.old-{time}; a second process is refused while the first runs. Under the lock the
    temporary files of killed processes are deleted, and args.json is written atomically
    (kept as written at the run's start when resuming). Refuses a location that cannot be
    written, before any work; only the main process touches files."""
    option = "--resume" if resume else "--run-name"
    run_dir = (os.path.dirname(resume) or ".") if resume else os.path.join("runs", args.run_name)
    if not is_main_process():
        yield run_dir
        return
    problem = output_problem(run_dir, folder=True)
    if problem:
        raise UserError(f"{option}: cannot write to {run_dir}: {problem}")
    lock = None
    try:
        try:
            os.makedirs(run_dir, exist_ok=True)
            lock = take_lock(run_dir, option, report)
            found = None if resume else held_run(run_dir)
            if found and start_over:
                aside = f"{run_dir}.old-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
                os.rename(run_dir, aside)  # the held lock moves with it
                release_lock(lock)
                lock = None
                os.makedirs(run_dir)
                lock = take_lock(run_dir, option, report)
                report(f"--start-over: the earlier run in {run_dir} moved to {aside}", flush=True)
            elif found:
                raise UserError(
                    f"--run-name: {run_dir} already holds a run ({found}); continue it with "
                    f"--resume {os.path.join(run_dir, 'checkpoint.npz')}, start it again with "
                    "--start-over (moves it aside), or choose another --run-name")
            left = remove_temporaries(run_dir)
            if left:
                report(f"note: removed {', '.join(left)} left in {run_dir} by a killed run",
                       flush=True)
            args_path = os.path.join(run_dir, "args.json")
            if not (resume and os.path.exists(args_path)):
                text = json.dumps(dataclasses.asdict(args), indent=2).encode()
                write_atomically(args_path, lambda f: f.write(text))
        except OSError as error:  # what the check cannot see (a full disk, a race)
            raise UserError(f"{option}: cannot write to {run_dir}: "
                            f"{error.strerror or error}") from None
        with SignalStop(report, lambda signum: stopped_early(signum, run_dir, resume)) as stop:
            ACTIVE_STOPS.append(stop)
            try:
                yield run_dir
            finally:
                ACTIVE_STOPS.remove(stop)
    finally:
        if lock is not None:
            release_lock(lock)


NOT_A_RUN = ("args.json", LOCK_NAME, "metrics.jsonl")  # what a run that trained nothing leaves


def stopped_early(signum: int, run_dir: str, resume: Optional[str]) -> str:
    """A signal before the first iteration finished: a new run's folder, which holds nothing
    trained, is removed; a resumed run's checkpoint is as it was. Returns the line to print."""
    stopped = f"stopped by {signal_name(signum)} before the first iteration finished"
    if resume:
        return f"{stopped}; {resume} is unchanged; continue with: {resume_command(resume)}"
    with contextlib.suppress(OSError):
        if held_run(run_dir) is None and set(os.listdir(run_dir)) <= set(NOT_A_RUN):
            for name in os.listdir(run_dir):
                os.remove(os.path.join(run_dir, name))
            os.rmdir(run_dir)
    if os.path.exists(run_dir):
        return f"{stopped}; nothing was trained ({run_dir} is kept: it holds other files)"
    return f"{stopped}; nothing was trained, and {run_dir} is removed"


def open_log(run_dir: str, iteration: int):
    """run_dir/metrics.jsonl opened for appending, first cut back to the lines of iterations
    1..iteration (the checkpoint the run continues from; 0 for a new run): a run resumed after
    a kill logs the iterations after its checkpoint again, and each must appear once. A line
    torn by a kill is dropped; of two lines of one iteration (a log from before this cut), the
    later is kept. The cut is atomic (write_atomically)."""
    path = os.path.join(run_dir, "metrics.jsonl")
    if os.path.exists(path):
        with open(path, "rb") as f:
            lines = f.readlines()
        kept = {}
        for line in lines:
            try:
                number = json.loads(line)["iteration"]
            except (ValueError, KeyError, TypeError):
                continue
            if isinstance(number, int) and 1 <= number <= iteration:
                kept[number] = line.rstrip(b"\n") + b"\n"
        cut = [kept[number] for number in sorted(kept)]
        if cut != lines:
            write_atomically(path, lambda f: f.writelines(cut))
    return open(path, "a")


def output_problem(path: str, folder: bool) -> Optional[str]:
    """Why path cannot be written as a folder (or a file), or None. Missing parent folders are
    created when the output is written, so the nearest existing one must be a writable folder;
    checked before any work, so that a mistake costs no simulation or training. evaluate.py,
    sim2sim.py, export_policy.py and the benchmarks check their outputs with it."""
    if not path:
        return "the path is empty"
    if os.path.exists(path):
        if folder != os.path.isdir(path):
            return (f"{path} is a folder, not a file" if os.path.isdir(path)
                    else f"{path} is a file, not a folder")
        if not os.access(path, os.W_OK | (os.X_OK if folder else 0)):
            return f"{path} is not writable"
        return None
    parent = os.path.dirname(os.path.abspath(path))
    while not os.path.exists(parent):
        parent = os.path.dirname(parent)
    if not os.path.isdir(parent):
        return f"{parent} is a file, not a folder"
    if not os.access(parent, os.W_OK | os.X_OK):
        return f"{parent} is not writable"
    return None


def to_python(metrics: dict) -> dict:
    """Device metrics -> JSON-ready floats; NaN and inf (nothing measured) -> None."""
    out = {}
    for key, value in metrics.items():
        value = float(value)
        out[key] = value if math.isfinite(value) else None
    return out


def flatten_groups(groups: dict) -> dict:
    """{"charts": {"cost": x}, "hinf": {"eta": y}} -> {"charts/cost": x, "hinf/eta": y}: the
    cleanRL habit of grouped metric names, the same keys in metrics.jsonl and wandb."""
    return {f"{group}/{name}": value for group, values in groups.items()
            for name, value in values.items()}


# ---------------------------------------------------------------------------------------------
# Signals
# ---------------------------------------------------------------------------------------------


SIGNAL_NAMES = {signal.SIGINT: "Ctrl-C", signal.SIGTERM: "SIGTERM"}


def signal_name(signum: int) -> str:
    return SIGNAL_NAMES.get(signum, f"signal {signum}")


def program_command(*flags: str) -> str:
    """The command that runs this program again with flags, as the user started it."""
    return shlex.join(["python", sys.argv[0] or "SCRIPT", *flags])


def resume_command(checkpoint_path: str) -> str:
    return program_command("--resume", checkpoint_path)


def next_steps(checkpoint_path: str, iterations: int, *evaluate_flags: str) -> str:
    """A finished run's next commands: evaluate its output, or train on for as long again."""
    return (f"evaluate with: {shlex.join(['python', 'evaluate.py', *evaluate_flags])}; train on "
            f"with: {resume_command(checkpoint_path)} --iterations {2 * iterations}")


ACTIVE_STOPS: list = []  # the SignalStop of the run folder being worked in (run_folder's)


class SignalStop:
    """Ctrl-C and SIGTERM in a run, as a context manager.

    Until arm() (the loop calls it when the first iteration has finished) nothing is trained,
    and a Python handler would run only when XLA's compile returns, minutes later at the
    paper's size: a watcher thread, woken through signal.set_wakeup_fd (XLA's compile releases
    the GIL), prints early_stop(signum)'s one line at once and ends the process with exit code
    128 + signum. After arm(), the first signal asks the loop to stop after the running
    iteration and save; a second Ctrl-C aborts at once. The previous handlers are restored on
    exit. early_stop: the line to print (it may clean up); None ends the process silently.
    """

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self, report: Callable = print, early_stop: Optional[Callable] = None):
        self.report = report
        self.early_stop = early_stop
        self.signal = None
        self.previous = {}
        self.armed = False
        self.wakeup = None  # (the previous wakeup fd, the pipe's write end)
        self.stopping = threading.Lock()

    def __enter__(self):
        if threading.current_thread() is not threading.main_thread():
            return self  # signals reach the main thread's handlers only
        self.previous = {sig: signal.signal(sig, self._stop_at_once) for sig in self.SIGNALS}
        read, write = os.pipe()
        os.set_blocking(write, False)
        self.wakeup = (signal.set_wakeup_fd(write, warn_on_full_buffer=False), write)
        threading.Thread(target=self._watch, args=(read,), daemon=True).start()
        return self

    def _watch(self, read: int):
        with os.fdopen(read, "rb", buffering=0) as pipe:
            while (byte := pipe.read(1)) and not self.armed:
                if byte[0] in self.SIGNALS:
                    self._stop_at_once(byte[0], None)

    def _stop_at_once(self, signum, _frame):
        if self.armed or not self.stopping.acquire(blocking=False):
            return
        try:
            line = self.early_stop(signum) if self.early_stop else None
            if line:
                self.report(line, flush=True)
        finally:
            os._exit(128 + signum)

    def _disarm_watch(self):
        if self.wakeup is not None:
            previous, write = self.wakeup
            signal.set_wakeup_fd(previous)
            os.close(write)  # the watcher reads the end of the pipe and returns
            self.wakeup = None

    def arm(self):
        self.armed = True
        self._disarm_watch()
        for sig in self.SIGNALS:
            signal.signal(sig, self._request)

    def _request(self, signum, _frame):
        self.signal = signum
        signal.signal(signal.SIGINT, signal.default_int_handler)
        self.report(f"{signal_name(signum)}: saving after this iteration", flush=True)

    def requested(self) -> bool:
        """A signal to any process stops all of them after the same iteration."""
        import jax
        from jax.experimental import multihost_utils

        requested = self.signal is not None
        if jax.process_count() > 1:
            requested = bool(np.any(multihost_utils.process_allgather(np.array(requested))))
        return requested

    def __exit__(self, *exc):
        self.armed = True
        self._disarm_watch()
        for sig, handler in self.previous.items():
            signal.signal(sig, handler)
        return False


# ---------------------------------------------------------------------------------------------
# The training loop around a jitted step
# ---------------------------------------------------------------------------------------------


CPU_NOTE_S = 2 * 3600  # a CPU run projected longer than this is told of the CPU-sized run


def cpu_note(seconds_per_iteration: float, iterations_left: int, cpu_command: Optional[str],
             backend: str) -> Optional[str]:
    """The line for a run on a machine without a GPU that would take hours, or None."""
    projected = seconds_per_iteration * iterations_left
    if backend != "cpu" or cpu_command is None or projected <= CPU_NOTE_S:
        return None
    return (f"note: no GPU here; at {seconds_per_iteration:.1f} s per iteration the "
            f"{iterations_left} iterations left take about {projected / 3600:.1f} h on this "
            f"machine; a CPU-sized run: {cpu_command}")


def start_training(args, args_type, changeable: Iterable[str], validate: Callable,
                   rollout_floats: int):
    """A training script's start, before its env is built: the compile cache, the resumed
    checkpoint's flags, validate(args), the multi-host join, the device mesh and the memory
    check. Returns (args, mesh, report: print on the main process, silent elsewhere)."""
    use_compile_cache()
    if args.resume:  # the checkpoint's run, continued longer or on other devices if asked
        args = resumed_args(args, args_type, changeable)
    args = validate(args)
    connect_processes(args.coordinator_address, args.num_processes, args.process_id)
    mesh = make_mesh(args.num_devices, args.num_envs, args.impl)
    check_memory(mesh.devices.flat, args.num_envs, args.rollout_length, rollout_floats)
    report = print if is_main_process() else (lambda *_, **__: None)
    return args, mesh, report


def show(value, spec: str) -> str:
    """value in format spec, or "-" in the same width where nothing was measured (None)."""
    return format(value, spec) if value is not None else "-".center(len(format(0.0, spec)))


def train_loop(step: Callable, state, *, iterations: int, steps_per_iteration: int,
               save: Callable, log: Callable, save_every: int, checkpoint_path: str,
               report: Callable = print, cpu_command: Optional[str] = None):
    """Calls state, metrics = step(state) until state.iteration reaches iterations; logs every
    iteration with its env steps and timings, saves every save_every iterations and at the end,
    and stops on a NaN (FloatingPointError, the last good checkpoint kept), on an output that
    cannot be written (SaveError naming the file and the last good checkpoint) or on a signal
    (SignalStop: at once while the first iteration compiles, after the running one and saved
    later; every stop names the --resume command). A resumed run saves first, so that its
    folder's policy (or attacker) file is the checkpoint's again before anything else happens.
    After the first timed iteration, a CPU run that would take hours prints cpu_note's line.
    Returns (state, the last iteration's
    metrics, whether a signal stopped it)."""
    import jax

    metrics, stopped = {}, False
    start_iteration = int(state.iteration)
    saved = [start_iteration] if start_iteration else []  # a resumed run's checkpoint

    def last_good() -> str:
        if not saved:
            return "no checkpoint was written yet"
        return (f"the last good checkpoint is {checkpoint_path}, iteration {saved[-1]}; "
                f"continue with: {resume_command(checkpoint_path)}")

    def writing(write: Callable, *arguments):
        try:
            write(*arguments)
        except OSError as error:
            raise SaveError(f"cannot write {error.filename or 'the run folder'}: "
                            f"{error.strerror or error} (errno {error.errno}); stopped, "
                            f"{last_good()}") from None

    if start_iteration:  # a kill between a save's two files left the second one behind
        writing(save, state)
    own = contextlib.nullcontext(ACTIVE_STOPS[-1]) if ACTIVE_STOPS else SignalStop(report)
    with own as stop:
        while int(state.iteration) < iterations and not (stopped := stop.requested()):
            started = time.time()
            state, device_metrics = step(state)
            metrics = to_python(jax.device_get(device_metrics))
            iteration = int(state.iteration)
            if not metrics.pop("finite"):
                raise FloatingPointError(
                    f"NaN or inf in losses or parameters at iteration {iteration}; stopping; "
                    f"{last_good()}")
            elapsed = time.time() - started
            metrics = {"env_steps": iteration * steps_per_iteration,
                       "charts/steps_per_s": steps_per_iteration / elapsed,
                       "charts/iteration_s": elapsed, **metrics}
            if iteration == start_iteration + 1:
                report(f"first iteration (compile + run) took {elapsed:.1f} s", flush=True)
                stop.arm()  # from now on a signal saves and stops after the running iteration
            elif iteration == start_iteration + 2:
                note = cpu_note(elapsed, iterations - iteration, cpu_command,
                                jax.default_backend())
                if note:
                    report(note, flush=True)
            writing(log, iteration, metrics)
            if iteration % save_every == 0 or iteration == iterations:
                writing(save, state)
                saved.append(iteration)
    if stopped:
        writing(save, state)
        report(f"stopped by {signal_name(stop.signal)} at iteration {int(state.iteration)}; "
               f"checkpoint saved to {checkpoint_path}; continue with: "
               f"{resume_command(checkpoint_path)}", flush=True)
    return state, metrics, stopped


class MetricsLog:
    """Every iteration's metrics to runs/{run_name}/metrics.jsonl and, with --track, to wandb,
    under the same keys; every log_every iterations (and at the last) the script's progress
    line, line(iteration, metrics). write False (not the main process): nothing is written."""

    def __init__(self, args, run_dir: str, write: bool = True, start_iteration: int = 0):
        self.args = args  # the log is cut back to start_iteration: each iteration is one line
        self.compiled = start_iteration + 1  # its time is mostly the compile's: no throughput
        self.file = open_log(run_dir, start_iteration) if write else open(os.devnull, "a")
        self.write = write
        self.wandb = None
        if args.track and write:
            import wandb

            self.wandb = wandb.init(project=args.wandb_project_name, entity=args.wandb_entity,
                                    name=args.run_name, config=dataclasses.asdict(args),
                                    dir=run_dir, resume="allow")

    def line(self, iteration: int, metrics: dict) -> str:
        raise NotImplementedError

    def log(self, iteration: int, metrics: dict):
        self.file.write(json.dumps({"iteration": iteration, **metrics}) + "\n")
        self.file.flush()
        if self.wandb is not None:
            self.wandb.log(metrics, step=iteration)
        if self.write and (iteration % self.args.log_every == 0
                           or iteration == self.args.iterations):
            print(self.line(iteration, metrics), flush=True)

    def close(self):
        self.file.close()
        if self.wandb is not None:
            self.wandb.finish()


def run_training(args, mesh, report: Callable, *, init: Callable, make_step: Callable,
                 save_policy: Callable, logger: type, cpu_command: Optional[str]) -> dict:
    """A training script's run once its env is built: the run's folder; init() -> (state,
    sharding), or the checkpoint's state with --resume; make_step(sharding), the jitted step;
    train_loop, saving checkpoint.npz and save_policy(policy path, state) and logging with
    logger(args, run_dir, write, start_iteration), a MetricsLog. Returns the last metrics."""
    import jax

    with run_folder(args, args.resume, args.start_over, report) as run_dir:
        state, sharding = init()
        if args.resume:
            state = to_devices(load_checkpoint(args.resume, state), sharding)
            report(f"resumed from {args.resume} at iteration {int(state.iteration)} of "
                   f"{args.iterations}", flush=True)
        step = make_step(sharding)
        checkpoint_path = os.path.join(run_dir, "checkpoint.npz")
        policy_path = os.path.join(run_dir, "policy.npz")

        def save(state):
            save_checkpoint(checkpoint_path, state, args)
            save_policy(policy_path, state)

        report(f"run {args.run_name}: disturber={args.disturber} hinf_loss={args.hinf_loss} "
               f"num_envs={args.num_envs} rollout={args.rollout_length} devices={mesh.size} "
               f"processes={jax.process_count()} -> {run_dir}", flush=True)
        report(f"compiling the train step and running iteration {int(state.iteration) + 1}: on "
               "a 2-core CPU about 1 min at 8 envs, 2.5 min at 512, 4.5 min at 4096; Ctrl-C or "
               "SIGTERM stops at once until it is done", flush=True)
        log = logger(args, run_dir, is_main_process(), int(state.iteration))
        try:
            state, metrics, stopped = train_loop(
                step, state, iterations=args.iterations,
                steps_per_iteration=args.num_envs * args.rollout_length, save=save, log=log.log,
                save_every=args.save_every, checkpoint_path=checkpoint_path, report=report,
                cpu_command=cpu_command)
        finally:
            log.close()
        if not stopped:
            report(f"done: {int(state.iteration)} iterations; checkpoint {checkpoint_path}, "
                   f"policy {policy_path}; " + next_steps(
                       checkpoint_path, args.iterations, "--policy", policy_path), flush=True)
    return metrics
