"""tools/summarise_runs.py: block means, and the env steps and wall time each block ends at."""

import json
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                "tools"))
import summarise_runs  # noqa: E402


def test_blocks_report_env_steps_wall_time_and_means(tmp_path):
    run = tmp_path / "run_a"
    run.mkdir()
    records = [{"iteration": i, "env_steps": 1000 * i, "charts/iteration_s": 30.0,
                "charts/task_reward": float(i), "charts/fall_fraction": None if i == 2 else 0.5}
               for i in range(1, 5)]
    records[0]["charts/iteration_s"] = 90.0  # the compile
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    rows = summarise_runs.block_means(summarise_runs.read_log(str(run)),
                                      ("charts/task_reward", "charts/fall_fraction"), 2)
    assert rows == [("1-2", 0.002, 2.0, [1.5, 0.5]), ("3-4", 0.004, 3.0, [3.5, 0.5])]
    args = summarise_runs.Args(runs=(str(run),), keys=("charts/task_reward",), block=2)
    assert "| run_a | 3-4 | 0.00 | 3.0 | 3.500 |" in summarise_runs.table(args)


def test_a_resumed_runs_repeated_iterations_count_once_as_the_resumed_run_logged_them(tmp_path):
    """Stopped at iteration 3 after a checkpoint at 2 and resumed: iteration 3 is in the log
    twice, and the resumed run's record (the later line) is the one that led on."""
    run = tmp_path / "run_b"
    run.mkdir()
    lines = [{"iteration": i, "env_steps": 10 * i, "charts/task_reward": float(i)}
             for i in (1, 2, 3)]
    lines += [{"iteration": i, "env_steps": 10 * i, "charts/task_reward": 10.0 * i}
              for i in (3, 4)]
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    log = summarise_runs.read_log(str(run))
    assert [r["iteration"] for r in log] == [1, 2, 3, 4]
    assert [r["charts/task_reward"] for r in log] == [1.0, 2.0, 30.0, 40.0]
    rows = summarise_runs.block_means(log, ("charts/task_reward",), 2)
    assert [(r[0], r[3]) for r in rows] == [("1-2", [1.5]), ("3-4", [35.0])]


def test_a_committed_runs_gzipped_log_reads_as_its_plain_log(tmp_path):
    """docs/ keeps logs as metrics.jsonl.gz: the same records, the same block means."""
    import gzip
    records = [{"iteration": i, "env_steps": 10 * i, "charts/task_reward": float(i)}
               for i in (1, 2, 3, 4)]
    text = "".join(json.dumps(r) + "\n" for r in records)
    plain, packed = tmp_path / "plain", tmp_path / "packed"
    plain.mkdir(), packed.mkdir()
    (plain / "metrics.jsonl").write_text(text)
    with gzip.open(packed / "metrics.jsonl.gz", "wt") as f:
        f.write(text)
    assert summarise_runs.read_log(str(packed)) == summarise_runs.read_log(str(plain)) == records
    assert summarise_runs.block_means(summarise_runs.read_log(str(packed)),
                                      ("charts/task_reward",), 2)[1][3] == [3.5]


def test_a_panel_leaves_out_only_the_runs_where_its_metric_plays_no_part(tmp_path):
    """eta acts through the learned disturber or the H-infinity term's h_t (ours-no-disturber
    uses it), lambda only with the loss, the push only with a learned disturber."""
    variants = {"ours": ("learned", True), "ours-no-hinf": ("learned", False),
                "ours-no-disturber": ("curriculum", True), "baseline": ("curriculum", False)}
    acts = {}
    for name, (disturber, hinf_loss) in variants.items():
        (tmp_path / name).mkdir()
        (tmp_path / name / "args.json").write_text(
            json.dumps({"disturber": disturber, "hinf_loss": hinf_loss}))
        acts[name] = {key: summarise_runs.acts_in(str(tmp_path / name), key)
                      for key in ("hinf/eta", "hinf/lambda", "hinf/push_N", "charts/cost")}
    assert acts["ours"] == dict.fromkeys(acts["ours"], True)
    assert acts["ours-no-hinf"] == {"hinf/eta": True, "hinf/lambda": False, "hinf/push_N": True,
                                    "charts/cost": True}
    assert acts["ours-no-disturber"] == {"hinf/eta": True, "hinf/lambda": True,
                                         "hinf/push_N": False, "charts/cost": True}
    assert acts["baseline"] == {"hinf/eta": False, "hinf/lambda": False, "hinf/push_N": False,
                                "charts/cost": True}
    assert summarise_runs.acts_in(str(tmp_path / "no_args_here"), "hinf/eta")
