"""The whole GR-RL pipeline on the shoe-lacing task, stage after stage, in one run directory.

    python -m recipes.shoelace.pipeline                       # the quick preset (2-core CPU)
    python -m recipes.shoelace.pipeline preset=full device=cuda
    python -m recipes.shoelace.pipeline force=[filter]        # redo filter and everything after it
    python -m recipes.shoelace.pipeline run.name=try2 task.difficulty=0.3

Stages (``stages=``): collect_demos, train_progress, filter, train_policy, evaluate, warmup, steer,
report. A stage whose outputs exist (its ``done.json``) is skipped; ``force=true`` redoes all,
``force=[stage, ...]`` redoes those, and every stage after a redone one is redone too (its inputs
changed). An interrupted stage resumes from its checkpoints, under the config it started with. A stage
paused by a time limit is continued by the same command (with ``force`` in it too: the forced stages it
redid before it paused are kept). The config is validated, and the finished stages before the first one
run are checked against it, before any work starts. Prints one line per stage and the total wall time.

Seeds and ablations run as a Hydra multirun through a launcher (docs/sweeps.md), one run directory
per job, ``<run.root>/sweeps/<run.name>/<k>``; ``run.upstream`` lets the jobs start from one run's
finished stages, and ``python -m recipes.shoelace.collate`` tabulates the finished jobs::

    python -m recipes.shoelace.pipeline --multirun hydra/launcher=joblib run.upstream=runs/quick \
        stages=[train_policy,evaluate] 'train_policy.seeds=[0],[1],[2]'

A command line without Hydra flags (``-m``/``--multirun``, ``--cfg``, ...) composes the config
directly, as above; with them it goes through Hydra's own command line.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

from recipes.shoelace.config import CONF_DIR, forced_stages, load_config, validate
from recipes.shoelace.rundir import adopt_upstream, check_upstream, read_done, run_stage, StagePaused


def stage_functions() -> dict:
    from recipes.shoelace import (collect_demos, evaluate, filter, report, steer, train_policy,  # noqa: A004
                                  train_progress, warmup)

    mods = dict(collect_demos=collect_demos, train_progress=train_progress, filter=filter,
                train_policy=train_policy, evaluate=evaluate, warmup=warmup, steer=steer, report=report)
    return {k: m.run for k, m in mods.items()}


def run_pipeline(cfg) -> dict:
    fns = stage_functions()
    t0 = time.perf_counter()
    adopt_upstream(cfg, cfg.stages[0])
    # the finished stages before the first one listed are inputs too: made with this config, or refused before
    # any work (the listed ones are checked as they come, run_stage)
    check_upstream(cfg, cfg.stages[0])
    from recipes.shoelace.ray_backend import preflight

    # the stages that will run: from the first one not done (or forced) on, as the loop below redoes
    todo = [read_done(cfg, s) is None or s in forced_stages(cfg) for s in cfg.stages]
    preflight(cfg, list(cfg.stages)[todo.index(True):] if any(todo) else [])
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


def hydra_job(cfg) -> dict:
    """One job of a Hydra multirun (or of ``--run``): the pipeline in the job's own run directory.

    A multirun job's run directory is Hydra's job folder, ``<hydra.sweep.dir>/<hydra.sweep.subdir>`` (its
    ``.hydra/`` holds the job's config and overrides); the stages record the single-run command that
    redoes or resumes this job alone."""
    import multiprocessing as mp

    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    if mp.get_start_method(allow_none=True) not in (None, "fork", "spawn", "forkserver"):
        # a launcher worker (joblib's loky) made its own start method the default, and the stages' spawned
        # workers inherit that name and cannot resolve it ("cannot find context for 'loky'", hydra issue #964)
        mp.set_start_method("spawn", force=True)
    hc = HydraConfig.get()
    overrides = list(hc.overrides.task)
    if hc.mode == RunMode.MULTIRUN:
        job = Path(str(hc.sweep.dir)) / str(hc.sweep.subdir)
        cfg.run.root, cfg.run.name = str(job.parent), job.name
        overrides += [f"run.root={job.parent}", f"run.name={job.name}"]
    argv = sys.argv
    sys.argv = [__file__, *overrides]  # what done.json records as the command
    try:
        return run_pipeline(validate(cfg))
    finally:
        sys.argv = argv


def hydra_main(argv: list[str]):
    """Hydra's command line (``--multirun``, ``hydra/launcher=...``, ``--cfg job``, ...) over :func:`hydra_job`."""
    import hydra

    app = hydra.main(config_path=CONF_DIR, config_name="config", version_base=None)(hydra_job)
    saved = sys.argv
    sys.argv = [saved[0], *argv]  # hydra.main reads the command line from sys.argv
    try:
        return app()
    finally:
        sys.argv = saved


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    if any(a.startswith("-") for a in argv):  # a Hydra flag: a multirun, or Hydra's --cfg/--help/--info
        return hydra_main(argv)
    cfg = validate(load_config(argv))
    return run_pipeline(cfg)


if __name__ == "__main__":
    main()
