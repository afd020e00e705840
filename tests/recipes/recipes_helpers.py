"""Shared overrides for the recipe tests: a tiny pipeline in a temporary run directory."""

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
