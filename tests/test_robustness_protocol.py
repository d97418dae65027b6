"""reproduce.py robustness: the protocol of issue 32 (attackers of a fixed eta, a sweep of
sudden pushes, the continuous forces), its statistics over training seeds, its refusals and its
resume/skip logic. Nothing here trains or simulates: the steps' programs are replaced by fakes
where they would run (the protocol's commands are evaluate.py's and attack_disturber.py's,
tested in their own files)."""

import gzip
import json
import math
import os

import numpy as np
import pytest
from scipy import stats

import reproduce
from tests.test_evaluate import write_policy

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


# ---------------------------------------------------------------------------------------------
# statistics over training seeds
# ---------------------------------------------------------------------------------------------


def test_welch_p_against_hand_computed_values():
    # equal sizes and variances: Welch's t equals Student's, t = -3/sqrt(2/3) = -3.674 on 4
    # degrees of freedom, p = 0.0213 (the textbook value)
    assert reproduce.welch_p([1.0, 2.0, 3.0], [4.0, 5.0, 6.0]) == pytest.approx(0.0213116,
                                                                                 abs=1e-6)
    # unequal: t = (m_a - m_b) / sqrt(s_a^2/n_a + s_b^2/n_b), Welch-Satterthwaite dof
    a, b = np.array([1.0, 2.0, 4.0, 7.0]), np.array([2.0, 2.5, 3.0])
    va, vb = a.var(ddof=1) / a.size, b.var(ddof=1) / b.size  # 7/4 and 0.25/3
    t = (a.mean() - b.mean()) / math.sqrt(va + vb)
    dof = (va + vb) ** 2 / (va ** 2 / (a.size - 1) + vb ** 2 / (b.size - 1))
    assert (t, dof) == pytest.approx((1 / math.sqrt(1.75 + 0.25 / 3), 3.281356), abs=1e-6)
    assert reproduce.welch_p(a, b) == pytest.approx(2 * stats.t.sf(abs(t), dof), rel=1e-9)
    assert reproduce.welch_p(b, a) == pytest.approx(reproduce.welch_p(a, b))
    # undefined: one policy in a variant, or no spread at all
    assert reproduce.welch_p([1.0], [2.0, 3.0]) is None
    assert reproduce.welch_p([1.0, 1.0], [2.0, 2.0]) is None


def test_compare_variants_mean_t_interval_and_welch_over_training_seeds():
    values = {"ours": [1.0, 2.0, 3.0], "baseline": [4.0, 5.0, 6.0], "solo": [7.0]}
    out = reproduce.compare_variants(values, "ours")
    # mean 2, s = 1, half width t_{0.975, 2} s / sqrt(3) = 4.302653 / 1.732051 = 2.484138
    assert out["ours"]["mean"] == pytest.approx(2.0) and out["ours"]["n"] == 3
    assert out["ours"]["ci95"] == pytest.approx(2.484138, abs=1e-6)
    assert (out["ours"]["low"], out["ours"]["high"]) == pytest.approx((-0.484138, 4.484138),
                                                                      abs=1e-6)
    assert out["ours"]["welch_p"] is None  # the reference itself
    assert out["baseline"]["welch_p"] == pytest.approx(0.0213116, abs=1e-6)
    assert out["solo"]["ci95"] is None and out["solo"]["welch_p"] is None


def runs_for(label, episodes, attacker=None, policy=None):
    """A metrics.json run with the given per-episode values (one list per metric name)."""
    per_seed = {name: list(map(float, values)) for name, values in episodes.items()}
    return {"label": label, "policy": policy or f"{label}.npz", "attacker": attacker,
            "per_seed": per_seed}


def episodes(fell, ttf, error, cost, force=(10.0,)):
    n = len(fell)
    return {"fell": fell, "time_to_first_fall_s": ttf, "tracking_error": error,
            "mean_cost": cost, "mean_force_N": list(force) * (n // len(force))}


def test_summarise_condition_pools_attackers_and_keeps_the_two_intervals_apart():
    """A policy's value is its mean over its evaluation episodes (against all its attackers);
    the variant's is the mean of its policies' values, its interval over those policies."""
    where = {"variants": {"ours.1": "ours", "ours.2": "ours", "baseline.1": "baseline",
                          "baseline.2": "baseline"}}
    runs = {
        # two attackers (seeds) x 2 episodes each: fell 3 of 4 episodes
        "ours.1": [runs_for("ours.1", episodes([1, 0], [2, 20], [0.2, 0.4], [1, 1]), "a1"),
                   runs_for("ours.1", episodes([1, 1], [4, 6], [0.6, 0.8], [1, 1]), "a2")],
        "ours.2": [runs_for("ours.2", episodes([0, 0], [20, 20], [0.1, 0.1], [0.5, 0.5]), "a3"),
                   runs_for("ours.2", episodes([0, 1], [20, 10], [0.1, 0.3], [0.5, 0.7]), "a4")],
        "baseline.1": [runs_for("baseline.1", episodes([1, 1, 1, 1], [1, 1, 1, 1],
                                                       [0.5] * 4, [2, 2, 2, 2]))],
        "baseline.2": [runs_for("baseline.2", episodes([1, 1, 1, 0], [1, 2, 3, 20],
                                                       [0.5] * 4, [2, 2, 2, 1]))],
    }
    summary = reproduce.summarise_condition(runs, where, "ours")
    p1 = summary["policies"]["ours.1"]
    assert p1["episodes"] == 4 and p1["attackers"] == ["a1", "a2"]
    assert p1["fell"]["mean"] == pytest.approx(0.75) and p1["fell"]["n"] == 4
    # over the 4 pooled episodes: s = 0.5, t_{0.975, 3} = 3.182446
    assert p1["fell"]["ci95_over_episodes"] == pytest.approx(3.182446 * 0.5 / 2, abs=1e-6)
    assert p1["time_to_first_fall_s"]["mean"] == pytest.approx(8.0)
    assert summary["policies"]["ours.2"]["fell"]["mean"] == pytest.approx(0.25)
    ours = summary["variants"]["ours"]
    assert ours["n_policies"] == 2
    # over the 2 policies (training seeds): mean 0.5, s = 0.353553, t_{0.975, 1} = 12.706205
    assert ours["fell"]["mean"] == pytest.approx(0.5)
    assert ours["fell"]["ci95_over_training_seeds"] == pytest.approx(
        12.706205 * 0.353553 / math.sqrt(2), abs=1e-5)
    assert "ci95_over_episodes" not in ours["fell"]
    assert "ci95_over_training_seeds" not in p1["fell"]
    baseline = summary["variants"]["baseline"]
    assert baseline["fell"]["mean"] == pytest.approx(0.875)
    assert baseline["fell"]["welch_p_vs_reference"] == pytest.approx(
        stats.ttest_ind([1.0, 0.75], [0.75, 0.25], equal_var=False).pvalue)
    assert ours["fell"]["welch_p_vs_reference"] is None
    # the tracking error (identical in both baselines): no spread there, the interval is 0
    assert baseline["tracking_error"]["ci95_over_training_seeds"] == pytest.approx(0.0)


# ---------------------------------------------------------------------------------------------
# the plan, refusals, resume and skip
# ---------------------------------------------------------------------------------------------


@pytest.fixture
def repo(tmp_path, monkeypatch):
    """reproduce.REPO in tmp_path, with three zero policies (two of ours, one baseline)."""
    monkeypatch.setattr(reproduce, "REPO", str(tmp_path))
    monkeypatch.chdir(tmp_path)
    for k, name in enumerate(("o1", "o2", "b1")):
        write_policy(tmp_path / f"{name}.npz")
        with np.load(tmp_path / f"{name}.npz") as data:  # three different files
            arrays = dict(data) | {"__meta__": np.array(json.dumps({
                "robot": "aliengo", "iteration": k, "actor_hidden": [8], "variant": None}))}
        np.savez(tmp_path / f"{name}.npz", **arrays)
    write_policy(tmp_path / "biped.npz", robot="a1_biped")
    return tmp_path


def robustness_args(**kwargs):
    defaults = dict(policy=("ours=o1.npz", "ours=o2.npz", "baseline=b1.npz"), eta=(1.0, 2.0),
                    attacker_seeds=(1, 2), attack_sizes=(16, 8, 4), push_force=(50.0, 150.0),
                    seeds=2, episode_s=4.6, out_dir="out")
    return reproduce.RobustnessArgs(**(defaults | kwargs))


def test_plan_trains_an_attacker_per_policy_eta_and_seed_and_evaluates_each(repo):
    args = robustness_args()
    pairs = reproduce.validate_robustness(args)
    assert pairs == [("ours", "o1.npz"), ("ours", "o2.npz"), ("baseline", "b1.npz")]
    steps, where = reproduce.robustness_plan(args, pairs)
    assert where["labels"] == ["ours.1", "ours.2", "baseline.1"]
    attacks = [s for s in steps if s.command[1] == "attack_disturber.py"]
    evaluations = [s for s in steps if s.command[1] == "evaluate.py"]
    # each variant's policies are evaluated together, apart from the other variant's
    assert len(attacks) == 2 * 2 * 3 and len(evaluations) == 2 * (2 + 2 * 2)
    assert len({s.output for s in attacks}) == len(attacks)  # a folder per attacker
    for step in attacks:
        command = step.command
        assert "--fixed-eta" in command and step.iterations == 4
        assert command[command.index("--num-envs") + 1] == "16"
        assert command[command.index("--max-force") + 1] == "100.0"
    # each variant's sweep and continuous forces first, then per eta and seed each variant's
    # attackers and their evaluation, which names them in the policies' order
    assert [s.name for s in steps[:4]] == [
        "evaluate ours sudden_sweep", "evaluate ours continuous",
        "evaluate baseline sudden_sweep", "evaluate baseline continuous"]
    sweep = steps[0].command
    assert sweep[sweep.index("--push-force") + 1:sweep.index("--push-force") + 3] == ["50",
                                                                                      "150"]
    assert sweep[sweep.index("--policy") + 1:sweep.index("--labels")] == ["o1.npz", "o2.npz"]
    assert steps[0].output == os.path.join("out", "eval", "ours", "sudden_sweep",
                                           "metrics.json")
    attack = next(s for s in evaluations if s.name == "evaluate ours attack_eta2_seed1")
    named = attack.command[attack.command.index("--attacker") + 1:][:2]
    assert named == [where["attackers"][(label, 2.0, 1)] for label in ("ours.1", "ours.2")]
    assert steps.index(attack) > max(steps.index(s) for s in attacks if s.output in named)
    assert all(s.needed_by is attack for s in attacks if s.output in named)
    assert where["attack"][(2.0, 1)] == [attack.output, os.path.join(
        "out", "eval", "baseline", "attack_eta2_seed1", "metrics.json")]
    # the two policies of ours have attackers of their own (the hash covers the file)
    assert where["attackers"][("ours.1", 1.0, 1)] != where["attackers"][("ours.2", 1.0, 1)]
    reproduce.check_steps(steps)  # every command passes its own program's checks


@pytest.mark.parametrize("flags, message", [
    ([], "--policy: give the policies"),
    (["--policy", "ours=missing.npz"], "--policy: no policy file at missing.npz"),
    (["--policy", "ours=o1.npz", "ours=o1.npz"], "--policy: o1.npz is given twice"),
    (["--policy", "ours=o1.npz", "baseline=copy.npz"], "--policy: copy.npz is given twice"),
    (["--policy", "our s=o1.npz"], "--policy: a variant name is letters"),
    (["--policy", "o1.npz"], "--policy: o1.npz records no variant; give VARIANT=o1.npz"),
    (["--policy", "ours=biped.npz"], "--policy: biped.npz is a a1_biped policy"),
    (["--policy", "ours=not_a_policy.txt"], "--policy: not_a_policy.txt is not a policy file"),
    (["--policy", "baseline=b1.npz"], "--reference: no policy of variant 'ours'"),
    (["--policy", "ours=o1.npz", "--eta", "0"], "--eta: must be positive and finite, got 0.0"),
    (["--policy", "ours=o1.npz", "--eta", "1", "1"], "--eta: give one or more different"),
    (["--policy", "ours=o1.npz", "--attacker-seeds", "-1"], "--attacker-seeds: must be in"),
    (["--policy", "ours=o1.npz", "--attack-sizes", "0", "24", "10"],
     "--attack-sizes: num_envs, rollout_length and iterations must be >= 1"),
    (["--policy", "ours=o1.npz", "--push-force", "-5"],
     "step 'evaluate ours sudden_sweep': --push-force: must be positive"),
    (["--policy", "ours=o1.npz", "--terrain", "moon"],
     "step 'evaluate ours sudden_sweep': --terrain: unknown terrain 'moon'"),
    (["--policy", "ours=o1.npz", "--out-dir", "o1.npz"], "--out-dir: o1.npz is a file"),
])
def test_bad_flags_are_refused_in_one_line(repo, capsys, flags, message):
    (repo / "not_a_policy.txt").write_text("no")
    (repo / "copy.npz").write_bytes((repo / "o1.npz").read_bytes())
    assert reproduce.cli(["robustness", *flags]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {message}"), captured.err
    assert not (repo / "out").exists() and not (repo / "runs").exists()


def write_metrics(path, expect, runs):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(expect | {"runs": runs}))


def test_an_evaluation_counts_as_done_only_for_its_policies_and_sizes(repo):
    args = robustness_args()
    steps, _ = reproduce.robustness_plan(args, reproduce.validate_robustness(args))
    sweep = steps[0]
    assert not reproduce.done(sweep)
    write_metrics(repo / sweep.output, sweep.expect, [])
    assert reproduce.done(sweep)
    for key, other in (("labels", ["a", "b", "c"]), ("seeds", 32), ("push_force_N", [50.0]),
                       ("policies", ["o1.npz", "o2.npz", "x.npz"])):
        write_metrics(repo / sweep.output, sweep.expect | {key: other}, [])
        assert not reproduce.done(sweep), key
    (repo / sweep.output).write_text("{truncated")
    assert not reproduce.done(sweep)


def test_a_gzipped_evaluation_counts_as_done_and_is_read_as_the_plain_one(repo):
    """docs/ keeps large metrics.json files as metrics.json.gz: --report-only reads them."""
    args = robustness_args()
    steps, _ = reproduce.robustness_plan(args, reproduce.validate_robustness(args))
    sweep = steps[0]
    write_metrics(repo / sweep.output, sweep.expect, [{"label": "o1"}])
    plain = reproduce.load_metrics(sweep.output)
    with open(repo / sweep.output, "rb") as f, gzip.open(f"{repo / sweep.output}.gz", "wb") as g:
        g.write(f.read())
    os.remove(repo / sweep.output)
    assert reproduce.done(sweep) and reproduce.load_metrics(sweep.output) == plain
    assert plain["runs"] == [{"label": "o1"}]
    with gzip.open(f"{repo / sweep.output}.gz", "wt") as g:
        g.write(json.dumps(sweep.expect | {"seeds": 32, "runs": []}))
    assert not reproduce.done(sweep)
    (repo / f"{sweep.output}.gz").write_bytes(b"not gzip")
    assert not reproduce.done(sweep)


def test_an_attacker_counts_as_done_at_its_iterations_and_resumes_before(repo):
    args = robustness_args()
    steps, _ = reproduce.robustness_plan(args, reproduce.validate_robustness(args))
    attack = next(s for s in steps if s.command[1] == "attack_disturber.py")
    attacker = repo / attack.output
    attacker.parent.mkdir(parents=True)
    for iteration, finished in ((2, False), (4, True), (6, True)):
        np.savez(attacker, __meta__=np.array(json.dumps({"iteration": iteration})))
        assert reproduce.done(attack) == finished, iteration
    assert reproduce.resumable(attack) is None
    (attacker.parent / "checkpoint.npz").write_bytes(b"")
    assert reproduce.resumable(attack) == os.path.join(os.path.dirname(attack.output),
                                                       "checkpoint.npz")


def test_an_attacker_is_done_once_its_evaluation_is_and_a_new_variant_adds_only_its_steps(
        repo):
    """The protocol goes on over sessions whose runs/ did not survive: a finished evaluation
    needs its attackers no more, and the evaluations of the variants there were stay done
    when a variant joins."""
    args = robustness_args(policy=("ours=o1.npz", "ours=o2.npz"), eta=(1.0,),
                           attacker_seeds=(1,))
    steps, _ = reproduce.robustness_plan(args, reproduce.validate_robustness(args))
    attack_eval = steps[-1]
    attacks = [s for s in steps if s.command[1] == "attack_disturber.py"]
    assert len(attacks) == 2 and not any(reproduce.done(s) for s in attacks)
    write_metrics(repo / attack_eval.output, attack_eval.expect, [])
    assert all(reproduce.done(s) for s in attacks)
    assert not (repo / "runs").exists()  # no attacker file: done by the evaluation alone
    for step in steps[:2]:
        write_metrics(repo / step.output, step.expect, [])
    joined = robustness_args(eta=(1.0,), attacker_seeds=(1,))  # + baseline=b1.npz
    more, _ = reproduce.robustness_plan(joined, reproduce.validate_robustness(joined))
    assert [s for s in more if s.name.startswith("evaluate ours")] == [
        s for s in steps if s.command[1] == "evaluate.py"]
    assert [s.name for s in more if not reproduce.done(s)] == [
        "evaluate baseline sudden_sweep", "evaluate baseline continuous",
        "attack baseline.1 (eta 1, seed 1)", "evaluate baseline attack_eta1_seed1"]


def test_run_steps_skips_done_work_resumes_stopped_attackers_and_stops_at_a_failure(
        repo, monkeypatch, capsys):
    args = robustness_args(eta=(1.0,), attacker_seeds=(1,))
    steps, where = reproduce.robustness_plan(args, reproduce.validate_robustness(args))
    (sweep, continuous, baseline_sweep, baseline_continuous, attack1, attack2, attack_eval,
     attack3, baseline_attack_eval) = steps
    for step in (sweep, baseline_sweep, baseline_continuous):  # done
        write_metrics(repo / step.output, step.expect, [])
    (repo / os.path.dirname(attack1.output)).mkdir(parents=True)  # stopped: a checkpoint
    (repo / os.path.dirname(attack1.output) / "checkpoint.npz").write_bytes(b"")
    (repo / os.path.dirname(attack2.output)).mkdir(parents=True)  # no checkpoint: start over
    calls = []

    def fake_call(command, cwd):
        calls.append(command)
        return 1 if command[1] == "evaluate.py" and "attack" in command else 0

    monkeypatch.setattr(reproduce.subprocess, "call", fake_call)
    timings, failed = reproduce.run_steps(steps, False, {})
    assert failed == attack_eval.name
    assert [c[1] for c in calls] == ["evaluate.py"] + ["attack_disturber.py"] * 2 + [
        "evaluate.py"]
    assert calls[1][-2:] == ["--resume", os.path.join(os.path.dirname(attack1.output),
                                                      "checkpoint.npz")]
    assert calls[2][-1] == "--start-over"
    assert timings[0] == {"step": sweep.name, "skipped": True}
    out = capsys.readouterr()
    assert "[1/9] evaluate ours sudden_sweep: done already" in out.out
    assert f"error: step '{attack_eval.name}' failed (exit 1)" in out.err
    # everything done: nothing runs
    calls.clear()
    monkeypatch.setattr(reproduce, "done", lambda step: True)
    assert reproduce.run_steps(steps, False, {}) == (
        [{"step": s.name, "skipped": True} for s in steps], None) and not calls


def test_a_failed_step_stops_the_command_with_exit_1_and_a_report_of_what_there_is(
        repo, monkeypatch, capsys):
    monkeypatch.setattr(reproduce.subprocess, "call", lambda command, cwd: 3)
    code = reproduce.cli(["robustness", "--policy", "ours=o1.npz", "--eta", "1",
                          "--attacker-seeds", "1", "--out-dir", "out"])
    out = capsys.readouterr()
    assert code == 1 and "error: step 'evaluate ours sudden_sweep' failed (exit 3)" in out.err
    report = json.loads((repo / "out" / "robustness.json").read_text())
    assert report["conditions"] == [] and report["steps"][0]["exit_code"] == 3


def test_report_from_evaluations(repo, capsys):
    """robustness.json, .md and .png from metrics.json files of the evaluations (as
    evaluate.py writes them), by --report-only; conditions whose evaluation is missing are
    left out."""
    args = robustness_args(eta=(1.0,), attacker_seeds=(1, 2))
    steps, where = reproduce.robustness_plan(args, reproduce.validate_robustness(args))
    by_name = {s.name: s for s in steps}
    labels = where["labels"]

    def run(label, fell, **extra):
        values = episodes(fell, [4.6 if not f else 2.0 for f in fell], [0.3, 0.5], [0.4, 0.6])
        return runs_for(label, values, policy=where["policies"][label]) | extra

    def write(name, runs):  # each variant's evaluation holds its own policies' runs
        for variant in ("ours", "baseline"):
            step = by_name[f"evaluate {variant} {name}"]
            write_metrics(repo / step.output, step.expect, [
                r for r in runs if where["variants"][r["label"]] == variant])

    write("sudden_sweep", [
        run(label, fell, push_force_N=magnitude)
        for magnitude, falls in ((50.0, ([0, 0], [0, 1], [1, 1])),
                                 (150.0, ([1, 1], [1, 1], [1, 1])))
        for label, fell in zip(labels, falls)])
    for seed, falls in ((1, ([0, 1], [1, 1], [1, 1])), (2, ([0, 0], [0, 1], [1, 1]))):
        write(f"attack_eta1_seed{seed}", [run(label, fell, attacker=f"att{seed}_{label}")
                                          for label, fell in zip(labels, falls)])
    assert reproduce.cli(["robustness", "--policy", *args.policy, "--eta", "1",
                          "--attack-sizes", "16", "8", "4", "--push-force", "50", "150",
                          "--seeds", "2", "--episode-s", "4.6", "--out-dir", "out",
                          "--report-only"]) == 0
    assert "wrote out/robustness.json, out/robustness.md, out/robustness.png" in \
        capsys.readouterr().out
    report = json.loads((repo / "out" / "robustness.json").read_text())
    assert report["variants"] == {"ours": ["o1.npz", "o2.npz"], "baseline": ["b1.npz"]}
    assert set(report["intervals"]) == {"over_training_seeds", "over_evaluation_episodes"}
    names = [(c["protocol"], c.get("push_force_N", c.get("eta"))) for c in report["conditions"]]
    assert names == [("sudden", 50.0), ("sudden", 150.0), ("attack", 1.0)]  # no continuous
    attack = report["conditions"][2]
    # pooled over the two attackers: ours.1 fell [0, 1] + [0, 0] -> 1/4, ours.2 3/4
    assert attack["policies"]["ours.1"]["fell"]["mean"] == pytest.approx(0.25)
    assert attack["policies"]["ours.1"]["attackers"] == ["att1_ours.1", "att2_ours.1"]
    ours = attack["variants"]["ours"]["fell"]
    assert ours["mean"] == pytest.approx(0.5)
    assert ours["ci95_over_training_seeds"] == pytest.approx(
        stats.t.ppf(0.975, 1) * np.std([0.25, 0.75], ddof=1) / math.sqrt(2))
    assert attack["variants"]["baseline"]["n_policies"] == 1
    assert attack["variants"]["baseline"]["fell"]["welch_p_vs_reference"] is None  # n = 1
    markdown = (repo / "out" / "robustness.md").read_text()
    assert "95% t-interval over training seeds" in markdown
    assert "over one policy's evaluation episodes" in markdown
    assert "| attack, eta 1 | ours | 2 | 0.50 ± 3.18 |" in markdown
    assert "| sudden 150 N | baseline | 1 | 1.00 |" in markdown
    assert "| attack, eta 1 | ours.1 (o1.npz) | 4 | 0.25 ± 0.80 |" in markdown
    png = (repo / "out" / "robustness.png").read_bytes()
    assert png[:8] == PNG_MAGIC and len(png) > 20000


def test_dry_run_lists_the_steps_and_marks_those_done(repo, capsys):
    args = robustness_args(eta=(1.0,), attacker_seeds=(1,))
    steps, _ = reproduce.robustness_plan(args, reproduce.validate_robustness(args))
    write_metrics(repo / steps[1].output, steps[1].expect, [])
    assert reproduce.cli(["robustness", "--policy", *args.policy, "--eta", "1",
                          "--attacker-seeds", "1", "--attack-sizes", "16", "8", "4",
                          "--push-force", "50", "150", "--seeds", "2", "--episode-s", "4.6",
                          "--out-dir", "out", "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "3 attackers (1 eta x 1 seeds x 3 policies) of 16 x 8 x 4, 6 evaluations; 1 of 9 " \
           "steps done" in out
    assert "# evaluate ours continuous (done)" in out
    assert "# evaluate ours sudden_sweep\n" in out
    assert sum(line.startswith("python attack_disturber.py") for line in out.splitlines()) == 3
    assert not (repo / "out" / "robustness.json").exists()
