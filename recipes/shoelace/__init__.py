"""The GR-RL pipeline on the ByteMini-v2 shoe-lacing task: one module per stage, plus what they share.

Stages (each ``python -m recipes.shoelace.<stage>``; none imports another): collect_demos,
train_progress, filter, train_policy, evaluate, warmup, steer, report; ``pipeline`` runs them in
order. Shared: ``config`` (composition + schema), ``rundir`` (run directory, stage runner),
``demos`` (the demonstration dataset), ``rollouts`` (envs, executors, episodes), ``training``
(loggers, train loop), ``models`` (the model family a run trains), ``steering_setup`` (the online
agent of warmup and steer).
"""
import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("RL_WARNINGS", "False")
