"""The whole GR-RL pipeline on the shoe-lacing task, stage after stage, in one run directory.

    python -m recipes.shoelace.pipeline                       # the quick preset (2-core CPU)
    python -m recipes.shoelace.pipeline preset=full device=cuda
    python -m recipes.shoelace.pipeline force=[filter]        # redo filter and everything after it
    python -m recipes.shoelace.pipeline run.name=try2 task.difficulty=0.3

Stages (``stages=``): collect_demos, train_progress, filter, train_policy, evaluate, warmup, steer,
report. A stage whose outputs exist (its ``done.json``) is skipped; ``force=true`` redoes all,
``force=[stage, ...]`` redoes those, and every stage after a redone one is redone too (its inputs
changed). An interrupted stage resumes from its checkpoints. The config is validated before any
work starts. Prints one line per stage and the total wall time.
"""
from __future__ import annotations

import sys
import time

from recipes.shoelace.config import load_config, validate
from recipes.shoelace.rundir import run_stage, StagePaused


def stage_functions() -> dict:
    from recipes.shoelace import (collect_demos, evaluate, filter, report, steer, train_policy,  # noqa: A004
                                  train_progress, warmup)

    mods = dict(collect_demos=collect_demos, train_progress=train_progress, filter=filter,
                train_policy=train_policy, evaluate=evaluate, warmup=warmup, steer=steer, report=report)
    return {k: m.run for k, m in mods.items()}


def run_pipeline(cfg) -> dict:
    fns = stage_functions()
    t0 = time.perf_counter()
    infos = {}
    redo = False
    for stage in cfg.stages:
        # an upstream stage was redone: this one's inputs changed, so it is redone too
        try:
            info = run_stage(cfg, stage, fns[stage], skip_done=True, force=redo)
        except StagePaused as paused:  # a resumable stop (a time limit): the later stages wait for it
            wall = time.perf_counter() - t0
            print(f"[pipeline] paused in {stage} after {wall / 60:.1f} min; the same command continues", flush=True)
            return {"wall_s": wall, "stages": infos, "paused": stage, "reason": str(paused)}
        infos[stage] = info
        redo = redo or not info.get("skipped", False)
    wall = time.perf_counter() - t0
    print(f"[pipeline] {len(cfg.stages)} stages in {wall / 60:.1f} min ({wall:.0f} s) -> "
          f"{cfg.run.root}/{cfg.run.name}/report/report.md", flush=True)
    return {"wall_s": wall, "stages": infos}


def main(argv=None):
    cfg = validate(load_config(list(sys.argv[1:] if argv is None else argv)))
    return run_pipeline(cfg)


if __name__ == "__main__":
    main()
