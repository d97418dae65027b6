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

import dataclasses
import json
import math
import os
import signal
import sys
import time
from typing import Callable, Iterable, Optional

import numpy as np

# ---------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------


class UserError(Exception):
    """A bad flag or file: reported as one line, exit code 2, no traceback."""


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


def check_run_name(run_name: str) -> None:
    """A run name is one folder under runs/: not empty, no path separators, not . or .."""
    if (not run_name or run_name in (".", "..") or "/" in run_name or "\\" in run_name
            or "\0" in run_name):
        raise UserError(f"--run-name: must be one folder name under runs/, got {run_name!r}")
    if len(run_name.encode()) > 200:
        raise UserError(f"--run-name: too long ({len(run_name.encode())} bytes; at most 200)")


def run_cli(main: Callable, args_type, argv: Optional[list[str]] = None) -> int:
    """Parses argv (default sys.argv[1:]) into args_type with tyro and runs main(args). A
    UserError is one stderr line and exit code 2; a FloatingPointError (the NaN stop) one line
    and exit code 1. tyro's own parse errors keep tyro's format, with exit code 2.

    With --resume, argv is parsed again with the checkpoint's arguments as the defaults, so
    that a flag not given keeps the checkpoint's value: `--resume FILE` alone continues the run
    to its own --iterations (parsed against the script's defaults, it went on to 5000)."""
    import tyro

    args = tyro.cli(args_type, args=argv)
    try:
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
    return 0


# ---------------------------------------------------------------------------------------------
# Devices: data parallel. A train step is written for the whole batch of environments; the env
# axis is split over a mesh of devices and XLA partitions the program (every mean over the batch
# becomes an all-reduce). Parameters are replicated, so every device holds the same values after
# every update.
# ---------------------------------------------------------------------------------------------


def connect_processes(coordinator_address: Optional[str], num_processes: Optional[int],
                      process_id: Optional[int]) -> None:
    """Multi-host: join the other processes (one per host) before any other JAX call. Each
    argument falls back to $JAX_COORDINATOR_ADDRESS, $JAX_NUM_PROCESSES, $JAX_PROCESS_ID."""
    import jax

    address = coordinator_address or os.environ.get("JAX_COORDINATOR_ADDRESS")
    if address is None:
        return
    num_processes = num_processes or int(os.environ.get("JAX_NUM_PROCESSES", "0"))
    if process_id is None:
        process_id = int(os.environ.get("JAX_PROCESS_ID", "-1"))
    if num_processes < 1 or not 0 <= process_id < num_processes:
        raise UserError("--coordinator-address needs --num-processes >= 1 and --process-id in "
                        f"[0, num_processes), got {num_processes} and {process_id}")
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


def write_npz(path: str, arrays: dict, meta: Optional[dict] = None):
    """Plain arrays (and meta as a JSON string in "__meta__") in one .npz, no pickle, written to
    a temporary file and then renamed, so that a run killed while saving keeps its previous
    file. Only the main process writes."""
    if not is_main_process():
        return
    if meta is not None:
        arrays = {**arrays, "__meta__": np.array(json.dumps(meta))}
    tmp = path + ".tmp.npz"
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def read_npz(path: str, what: str = "--resume") -> dict:
    if not os.path.isfile(path):
        raise UserError(f"{what}: no checkpoint at {path}")
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except Exception:  # a truncated or foreign file
        raise UserError(f"{what}: {path} is not a checkpoint written by this script") from None


def save_checkpoint(path: str, state, args):
    """Everything needed to resume (every leaf of the run's state, by name), with the run's
    arguments as a JSON string in "__args__"."""
    arrays = flatten_with_names(to_host(state))
    arrays["__args__"] = np.array(json.dumps(dataclasses.asdict(args)))
    write_npz(path, arrays)


def load_checkpoint(path: str, template):
    """The template's leaves from a checkpoint as numpy arrays, every name and shape checked."""
    import jax

    stored = read_npz(path)
    paths, treedef = jax.tree_util.tree_flatten_with_path(template)
    leaves = []
    for key_path, leaf in paths:
        name = jax.tree_util.keystr(key_path)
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
    """The Args a checkpoint's run was started with (lists back to tuples)."""
    stored = read_npz(path)
    try:
        values = json.loads(str(stored["__args__"]))
        return args_type(**{k: tuple(v) if isinstance(v, list) else v
                            for k, v in values.items()})
    except Exception:
        raise UserError(f"--resume: {path} is not a checkpoint written by this script") from None


def resumed_args(args, args_type, changeable: Iterable[str]):
    """The checkpoint's run, continued: its arguments, with only the fields in changeable
    (for example iterations, devices) taken from this command line. Any other flag set here to
    a value that differs from both its default and the checkpoint's is an error rather than
    silently ignored: a resumed run keeps the settings it was trained with."""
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
    return dataclasses.replace(stored, **{name: getattr(args, name) for name in changeable})


def prepare_run_dir(run_name: str, args, resuming: bool) -> str:
    """runs/{run_name}, created, with args.json (kept as written at the run's start when
    resuming). Refuses a location that cannot be written, before any work."""
    check_run_name(run_name)
    run_dir = os.path.join("runs", run_name)
    if not is_main_process():
        return run_dir
    problem = output_problem(run_dir, folder=True)
    if problem:
        raise UserError(f"--run-name: cannot write to {run_dir}: {problem}")
    try:
        os.makedirs(run_dir, exist_ok=True)
        args_path = os.path.join(run_dir, "args.json")
        if not (resuming and os.path.exists(args_path)):
            with open(args_path, "w") as f:
                json.dump(dataclasses.asdict(args), f, indent=2)
    except OSError as error:  # what the check cannot see (a full disk, a race)
        raise UserError(f"--run-name: cannot write to {run_dir}: "
                        f"{error.strerror or error}") from None
    return run_dir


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


class SignalStop:
    """Ctrl-C and SIGTERM in a training loop, as a context manager.

    Until arm() (the loop calls it when the first iteration has finished) a signal ends the
    process at once, by the signal's default action: nothing is trained yet, and a Python
    handler would run only when XLA's compile of the first iteration returns, minutes later at
    the paper's size. After arm(), the first signal asks the loop to stop after the running
    iteration and save; a second Ctrl-C aborts at once. The previous handlers are restored on
    exit.
    """

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self, report: Callable = print):
        self.report = report
        self.signal = None
        self.previous = {}

    def __enter__(self):
        self.previous = {sig: signal.signal(sig, signal.SIG_DFL) for sig in self.SIGNALS}
        return self

    def arm(self):
        for sig in self.SIGNALS:
            signal.signal(sig, self._request)

    def _request(self, signum, _frame):
        self.signal = signum
        signal.signal(signal.SIGINT, signal.default_int_handler)
        self.report(f"signal {signum}: saving after this iteration", flush=True)

    def requested(self) -> bool:
        """A signal to any process stops all of them after the same iteration."""
        import jax
        from jax.experimental import multihost_utils

        requested = self.signal is not None
        if jax.process_count() > 1:
            requested = bool(np.any(multihost_utils.process_allgather(np.array(requested))))
        return requested

    def __exit__(self, *exc):
        for sig, handler in self.previous.items():
            signal.signal(sig, handler)
        return False


# ---------------------------------------------------------------------------------------------
# The training loop around a jitted step
# ---------------------------------------------------------------------------------------------


def train_loop(step: Callable, state, *, iterations: int, steps_per_iteration: int,
               save: Callable, log: Callable, save_every: int, checkpoint_path: str,
               report: Callable = print):
    """Calls state, metrics = step(state) until state.iteration reaches iterations; logs every
    iteration with its env steps and timings, saves every save_every iterations and at the end,
    and stops on a NaN (FloatingPointError, the last good checkpoint kept) or on a signal
    (SignalStop: at once while the first iteration compiles, after the running one and saved
    later). Returns (state, the last iteration's metrics, whether a signal stopped it)."""
    import jax

    metrics, stopped = {}, False
    start_iteration = int(state.iteration)
    with SignalStop(report) as stop:
        while int(state.iteration) < iterations and not (stopped := stop.requested()):
            started = time.time()
            state, device_metrics = step(state)
            metrics = to_python(jax.device_get(device_metrics))
            iteration = int(state.iteration)
            if not metrics.pop("finite"):
                raise FloatingPointError(
                    f"NaN or inf in losses or parameters at iteration {iteration}; stopping. "
                    f"The last good checkpoint is {checkpoint_path} (if one was written).")
            elapsed = time.time() - started
            metrics = {"env_steps": iteration * steps_per_iteration,
                       "charts/steps_per_s": steps_per_iteration / elapsed,
                       "charts/iteration_s": elapsed, **metrics}
            if iteration == start_iteration + 1:
                report(f"first iteration (compile + run) took {elapsed:.1f} s", flush=True)
                stop.arm()  # from now on a signal saves and stops after the running iteration
            log(iteration, metrics)
            if iteration % save_every == 0 or iteration == iterations:
                save(state)
    if stopped:
        save(state)
        report(f"stopped by signal {stop.signal} at iteration {int(state.iteration)}; "
               f"checkpoint saved to {checkpoint_path}", flush=True)
    return state, metrics, stopped
