"""Shared overrides for the recipe tests: a tiny pipeline in a temporary run directory."""

TINY = [
    "collect_demos.num_demos=3",
    "collect_demos.checkpoint_every=2",
    "task.max_steps=80",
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
