"""Shared overrides for the recipe tests: a tiny pipeline in a temporary run directory, and a synthetic
run directory with the files the report reads."""
import json

TINY = [
    "collect_demos.num_demos=3",
    "collect_demos.checkpoint_every=2",
    "task.max_steps=80",
    "collect_demos.max_steps=null",  # the operator stops at the task's (tiny) limit too
    "train_progress.steps=30",
    "train_progress.baseline_steps=20",
    "train_progress.checkpoint_every=10",
    "filter.require_progress_check=false",  # a 30-step critic cannot pass the held-out check
    "train_progress.batch_slices=4",
    "train_policy.steps=20",
    "train_policy.batch_size=32",
    "train_policy.checkpoint_every=10",
    "model.hidden=[32,32]",
    "evaluate.episodes=2",
    "warmup.episodes=2",
    "warmup.realign_updates=5",
    "steer.rounds=2",
    "steer.episodes_per_round=2",
    "steer.updates_per_round=3",
    "steer.batch_slices=4",
    "steer.steps_per_batch=40",
    "steer.eval_every=1",
    "steer.eval_episodes=2",
]


def tiny(root, *extra):
    return [f"run.root={root}", "run.name=tiny", *TINY, *extra]


#: the rows and keys of report/summary.json (issue 19, item 8)
SUMMARY_ROWS = ("all", "filtered", "oracle_filtered", "filtered_mirror", "steered")
SUMMARY_PAIRED = ("filtered_vs_all", "filtered_mirror_vs_filtered", "steered_vs_filtered_mirror")
FILTER_MODELS = ("distributional", "scalar", "regression")


def check_summary_schema(summary: dict) -> None:
    """``summary`` has exactly the schema of issue 19, item 8, plus the seed-level tests (values: numbers,
    or null where not run)."""
    def number_or_none(x, lo=0.0, hi=1.0):
        assert x is None or (isinstance(x, (int, float)) and lo <= x <= hi), x

    assert set(summary) == {"rows", "paired_p", "paired_p_seed_level", "filter"}
    assert set(summary["rows"]) == set(SUMMARY_ROWS)
    for name, r in summary["rows"].items():
        assert set(r) == {"success", "ci95", "episodes", "seeds"}, name
        number_or_none(r["success"])
        if r["success"] is None:
            assert r["ci95"] is None and r["episodes"] is None and r["seeds"] is None
        else:
            lo, hi = r["ci95"]
            assert 0.0 <= lo <= r["success"] <= hi <= 1.0
            assert isinstance(r["episodes"], int) and isinstance(r["seeds"], int) and r["seeds"] >= 1
    assert set(summary["paired_p"]) == set(SUMMARY_PAIRED)
    assert set(summary["paired_p_seed_level"]) == set(SUMMARY_PAIRED)
    for p in (*summary["paired_p"].values(), *summary["paired_p_seed_level"].values()):
        number_or_none(p)
    assert set(summary["filter"]) == {"auroc_failed_attempt", "f1_failed_attempt", "progress_mae_heldout"}
    for k in ("auroc_failed_attempt", "f1_failed_attempt"):
        assert set(summary["filter"][k]) == set(FILTER_MODELS)
        for v in summary["filter"][k].values():
            number_or_none(v)
    number_or_none(summary["filter"]["progress_mae_heldout"], hi=float("inf"))


# ----------------------------------------------------------------------------- a synthetic run directory
def write_json_file(path, obj):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))


def layout_records(successes):
    return [{"layout": j, "env_seed": 100 + j, "picked": True, "threaded": bool(s), "handed_over": bool(s),
             "pulled_tight": bool(s), "success": bool(s), "length": 50, "finished": True, "failure": "none",
             "situation": f"start {j % 3}"} for j, s in enumerate(successes)]


def records_summary(recs):
    from recipes.shoelace.rollouts import summarize_records

    return summarize_records(recs)


def synthetic_run(root, *, optional: bool, outcomes: dict, steered=None):
    """A run directory with the files the report reads; ``outcomes[variant][seed][noise]`` = successes per layout."""
    from recipes.shoelace.config import STAGES

    run = root / "tiny"
    done = {"wall_s": 1.0, "line": "x", "command": "python -m recipes.shoelace.pipeline", "versions": {}}
    demos = {"demos": 3, "demo_success": 1.0, "demo_steps": 300, "retry_keyframes": 1, "suboptimal_fraction": 0.1,
             "hindsight_failures": 1, "demo_stage_rates": {k: 1.0 for k in ("picked", "threaded", "handed_over",
                                                                             "pulled_tight", "put_down")}}
    for s in STAGES[:5]:
        write_json_file(run / s / "done.json", {**done, "stage": s, "summary": {"kept_fraction": 0.9} if s == "filter" else
                                       demos if s == "collect_demos" else {}})
    policies = {}
    for v, per_seed in outcomes.items():
        policies[v] = {"seeds": {}}
        for seed, passes in per_seed.items():
            entry = policies[v]["seeds"][str(seed)] = {"policy": f"train_policy/{v}/seed_{seed}/policy_model.pt",
                                                       "noise": {}}
            for noise, succ in passes.items():
                rel = f"evaluate/{v}/seed_{seed}_{noise}.json"
                recs = layout_records(succ)
                write_json_file(run / rel, {"summary": records_summary(recs), "episodes": recs,
                                   "clips": {"success": None, "failure": None}})
                entry["noise"][noise] = {"file": rel, "success": sum(succ) / len(succ)}
    noises = list(next(iter(next(iter(outcomes.values())).values())))
    write_json_file(run / "evaluate" / "results.json", {"best": "all", "episodes": 10, "seed": 1000, "noise": noises,
                                               "seeds": [0, 1], "policies": policies})
    fq = {"models": {m: {"precision": 0.5, "recall": 0.4, "f1": 0.44, "auroc": 0.6, "steps": 300, "positives": 30,
                         "flagged": 20} for m in ("distributional", "scalar", "regression")}}
    if optional:
        fq["models_failed_attempt"] = {m: {**fq["models"][m], "auroc": a, "f1": f}
                                       for m, a, f in (("distributional", 0.81, 0.61), ("scalar", 0.7, 0.5),
                                                       ("regression", 0.6, 0.4))}
        write_json_file(run / "train_progress" / "progress_check.json",
               {"mae_heldout": 0.042, "threshold": 0.05, "passed": True, "episodes": 5, "gamma": 0.998,
                "reading": "given_success"})
        # the TD loss fell, but against the rollouts' own return (the fixed target) the critic got worse
        write_json_file(run / "warmup" / "done.json", {**done, "stage": "warmup", "summary": {}})
        write_json_file(run / "warmup" / "realign_check.json", {"heldout_loss_before": 3.5, "heldout_loss_after": 2.25,
                                                       "heldout_return_loss_before": 2.0, "heldout_return_loss_after": 2.5,
                                                       "heldout_value_mae_before": 0.3, "heldout_value_mae_after": 0.35,
                                                       "updates": 20, "realign_target": "td", "heldout_episodes": 4,
                                                       "heldout_successes": 1})
        write_json_file(run / "steer" / "online_curve.json", {"round": [1, 2], "env_steps": [500, 1000], "episodes": [2, 4],
                                                     "success": [0.5, 1.0], "eval_success": [None, 0.75]})
    write_json_file(run / "filter" / "filter_quality.json", fq)
    if steered is not None:
        recs = layout_records(steered)
        write_json_file(run / "steer" / "done.json", {**done, "stage": "steer",
                                             "summary": {"start_from": "filtered_mirror", "start_seed": 1}})
        write_json_file(run / "steer" / "final.json", {"summary": records_summary(recs), "episodes": recs,
                                              "clips": {"success": None, "failure": None}})
        write_json_file(run / "steer" / "online.json", {"episodes": recs[:4], "evals": [], "episodes_per_round": 2})
    return run
