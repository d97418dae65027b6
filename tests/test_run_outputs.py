"""What a run tells its user and where its outputs go (issue 33): --help whole, the progress
line, the no-GPU note, the stop and done commands, the compilation cache, output folders that
neither collide nor dirty the repository. No MJX compile here."""

import os
import signal
import subprocess
import sys

import pytest

import evaluate
import export_policy
import hinf_ppo_aliengo as hp
import run_utils
import sim2sim

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_help_lines_are_whole_and_the_description_is_one_paragraph(capsys):
    with pytest.raises(SystemExit):
        run_utils.parse_flags(evaluate.Args, ["--help"],
                              description=run_utils.description(evaluate.__doc__))
    text = " ".join(capsys.readouterr().out.split())
    assert "with 95% confidence intervals over seeds." in text  # was cut mid-sentence
    # a docstring over two source lines reads as one sentence (tyro kept the break: ragged)
    assert "several are compared, and must be of one robot" in text.replace("│ ", "")
    assert run_utils.join_help_lines("a b\n    c d\n\n    e") == "a b c d\n\ne"


def test_help_of_the_training_script_has_no_measurements():
    result = subprocess.run([sys.executable, os.path.join(REPO, "hinf_ppo_aliengo.py"), "--help"],
                            capture_output=True, text=True, timeout=60,
                            env={**os.environ, "COLUMNS": "100"})
    assert result.returncode == 0
    for anecdote in ("1.50 m/s", "1.13-1.20", "1.65 m/s", "0.98 m/s", "60 iterations", "~110"):
        assert anecdote not in result.stdout


def progress_line(capsys, terrain, iteration, start_iteration=0):
    args = hp.Args(terrain=terrain, iterations=10)
    logger = hp.Logger(args, os.getcwd(), write=True, start_iteration=start_iteration)
    logger.log(iteration, {"env_steps": 32 * iteration, "charts/steps_per_s": 1234.0,
                           "charts/terrain_level": 0.0})
    logger.close()
    return capsys.readouterr().out


def test_progress_line_throughput_and_level(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    compiling = progress_line(capsys, "flat", 1)
    assert "1,234 sps" not in compiling and "-    sps" in compiling  # the compile's iteration
    assert "1,234 sps" in progress_line(capsys, "flat", 2)
    assert "1,234 sps" not in progress_line(capsys, "flat", 6, start_iteration=5)  # a resume's
    assert "level" not in progress_line(capsys, "flat", 2)
    assert "level 0.00" in progress_line(capsys, "curriculum", 2)


def test_cpu_note_only_for_a_long_run_without_a_gpu():
    command = hp.CPU_COMMAND
    assert command.startswith("python hinf_ppo_aliengo.py --terrain flat --num-envs 512 ")
    note = run_utils.cpu_note(30.0, 4998, command, "cpu")
    assert note == ("note: no GPU here; at 30.0 s per iteration the 4998 iterations left take "
                    f"about 41.6 h on this machine; a CPU-sized run: {command}")
    assert run_utils.cpu_note(30.0, 4998, command, "gpu") is None
    assert run_utils.cpu_note(3.0, 100, command, "cpu") is None  # 5 minutes


def test_signal_names_and_stop_lines(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert run_utils.signal_name(signal.SIGINT) == "Ctrl-C"
    assert run_utils.signal_name(signal.SIGTERM) == "SIGTERM"
    monkeypatch.setattr(sys, "argv", ["hinf_ppo_aliengo.py"])
    os.makedirs("runs/new")
    for name in ("args.json", ".lock", "metrics.jsonl"):
        open(os.path.join("runs/new", name), "w").close()
    assert run_utils.stopped_early(signal.SIGINT, "runs/new", None) == (
        "stopped by Ctrl-C before the first iteration finished; nothing was trained, and "
        "runs/new is removed")
    assert not os.path.exists("runs/new")
    os.makedirs("runs/kept")
    open("runs/kept/notes.txt", "w").close()
    assert "runs/kept is kept" in run_utils.stopped_early(signal.SIGINT, "runs/kept", None)
    assert os.path.exists("runs/kept/notes.txt")
    assert run_utils.stopped_early(signal.SIGTERM, "runs/old", "runs/old/checkpoint.npz") == (
        "stopped by SIGTERM before the first iteration finished; runs/old/checkpoint.npz is "
        "unchanged; continue with: python hinf_ppo_aliengo.py --resume runs/old/checkpoint.npz")
    assert run_utils.next_steps("runs/a/checkpoint.npz", 500, "--policy", "runs/a/policy.npz") == (
        "evaluate with: python evaluate.py --policy runs/a/policy.npz; train on with: "
        "python hinf_ppo_aliengo.py --resume runs/a/checkpoint.npz --iterations 1000")


def test_compile_cache_in_the_user_cache_folder_and_off_by_switch(tmp_path):
    code = "import run_utils; print(run_utils.use_compile_cache())"
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    env["XDG_CACHE_HOME"] = str(tmp_path)

    def folder(**extra):
        result = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True,
                                text=True, timeout=60, env={**env, **extra})
        assert result.returncode == 0, result.stderr
        return result.stdout.strip()

    assert folder() == os.path.join(str(tmp_path), "hinf-loco", "jax")
    assert folder(HINF_LOCO_COMPILE_CACHE="0") == "None"
    assert folder(JAX_COMPILATION_CACHE_DIR="/tmp/elsewhere") == "/tmp/elsewhere"


def test_evaluate_default_folder_names_the_policy():
    def out(*policies, labels=()):
        return evaluate.default_out_dir(evaluate.Args(policy=policies, labels=labels,
                                                      protocol="sudden"))

    assert out("runs/a/policy.npz") == os.path.join("runs", "eval__a__sudden__flat")
    assert out("runs/a/policy.npz") != out("runs/b/policy.npz")
    assert out("runs/a/policy.npz", "runs/b/policy.npz") == os.path.join(
        "runs", "eval__a+b__sudden__flat")
    assert out("x/policy.npz", labels=("our run",)) == os.path.join(
        "runs", "eval__our_run__sudden__flat")


def test_export_of_a_committed_policy_stays_out_of_docs():
    committed = os.path.join(REPO, "docs", "walking_cpu", "combined_floor", "policy.npz")
    assert export_policy.default_out_dir(committed) == os.path.join(
        "runs", "export__combined_floor")
    assert export_policy.default_out_dir("runs/a/policy.npz") == os.path.join(
        os.path.abspath("runs/a"), "export")


def test_sim2sim_report_is_one_file_per_run(monkeypatch):
    args = sim2sim.Args(export_dir="runs/a/export", protocol="sudden", seed=3)
    monkeypatch.setattr(sim2sim.time, "strftime", lambda _: "20250101-120000")
    assert sim2sim.out_path(args) == os.path.join(
        "runs/a/export", "sim2sim__sudden__flat__seed3__20250101-120000.json")
    monkeypatch.setattr(sim2sim.time, "strftime", lambda _: "20250101-120001")
    assert sim2sim.out_path(args).endswith("120000.json")  # fixed for the run
    assert sim2sim.out_path(sim2sim.Args(export_dir="e", out="x.json")) == "x.json"
