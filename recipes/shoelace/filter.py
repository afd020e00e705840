"""Stage 3: score task progress on every demo step, filter with δ, measure the filter against labels.

    python -m recipes.shoelace.filter [key=value ...]

Scores every transition with the trained critic (:class:`torchrl_grrl.data.ProgressScorer`,
ρ = mean of the full-chunk head), applies the δ-drop filter (:func:`torchrl_grrl.data.filter_dataset`)
and stores both as annotations of the demo dataset (``progress_<model>``, ``drop_<model>``,
``suboptimal_<model>``; no data copied). The ablation baselines of ``train_progress`` are scored and
filtered the same way. Outputs ``<run>/filter/filter_quality.json`` (precision / recall / F1 /
AUROC of "suboptimal" per step, per progress model: ``"models"`` against every step the operator
labelled suboptimal, ``"models_failed_attempt"`` against the steps of failed attempts only, the
dataset's ``"failed_attempt_label"`` column) and ``progress_<i>.png`` plots of ρ along example
trajectories with retry keyframes and labelled mistakes, plus ``progress_examples.pt`` (the
curves, for the report).

Before any scoring the stage reads ``<run>/train_progress/progress_check.json`` and stops when the
critic failed its held-out check (ρ against the discounted Monte-Carlo success), unless
``filter.require_progress_check=false``: a filter on a critic that does not measure progress
removes arbitrary steps.

``filter.model`` picks whose mask the filtered BC rows use (the paper's distributional critic by
default; the scalar TD3+BC critic or the t/T regression as ablations), ``filter.window`` the number of
steps a drop is measured over (default: the chunk length).
"""
from __future__ import annotations

import torch

from recipes.shoelace.demos import dataset_path, keep_mask, teleop_rows
from recipes.shoelace.models import load_model, with_instructions
from recipes.shoelace.rundir import PROGRESS_CHECK, require_done, run_dir, stage_dir, stage_main
from torchrl_grrl.io import save_atomic, write_json_atomic

MODELS = ("distributional", "scalar", "regression")
#: the per-step bool column of failed-attempt steps in the demo datasets (``bytemini.teleop.FAILED_ATTEMPT_KEY``)
FAILED_ATTEMPT_KEY = "failed_attempt_label"


class ProgressCheckFailed(RuntimeError):
    """The progress critic failed its held-out check; the message names the error and the threshold."""


def require_progress_check(cfg) -> dict:
    """The train_progress stage's held-out check; raise :class:`ProgressCheckFailed` unless it passed
    (or ``filter.require_progress_check`` is false, when it is only read)."""
    import json

    path = run_dir(cfg) / "train_progress" / PROGRESS_CHECK
    required = bool(cfg.filter.require_progress_check)
    bypass = "set filter.require_progress_check=false to filter anyway"
    if not path.is_file():
        if required:
            raise ProgressCheckFailed(f"filter: {path} is missing (a train_progress stage from before the held-out "
                                      f"check): redo it with force=[train_progress], or {bypass}.")
        return {}
    check = json.loads(path.read_text())
    if required and not check.get("passed"):
        mae = check.get("mae_heldout")
        what = (f"its mean absolute error against the discounted Monte-Carlo success on "
                f"{check.get('episodes')} held-out successful demos is {mae:.3f}, above the threshold "
                f"{check.get('threshold')}" if mae is not None else
                "it could not be checked (no held-out successful demo)")
        raise ProgressCheckFailed(
            f"filter: the progress critic failed its held-out check: {what} ({path}). Its ρ does not track task "
            f"progress, so a δ-drop filter on it would remove arbitrary steps. Retrain it (e.g. more "
            f"train_progress.steps, another gamma or train_progress.bootstrap) or {bypass}.")
    return check


def example_trajectories(ds, k: int = 3) -> list[int]:
    """A successful demo with the most retries, a failed demo, and another successful one."""
    meta = ds.metadata
    teleop = [i for i, m in enumerate(meta) if m.source == "teleop"]
    succ = sorted((i for i in teleop if meta[i].success), key=lambda i: -len(meta[i].retry_keyframes))
    fail = [i for i in teleop if not meta[i].success]
    picks = succ[:1] + fail[:1] + succ[1:2]
    return (picks + [i for i in teleop if i not in picks])[:k]


def run(cfg) -> dict:
    from torchrl_grrl.data import LABEL_KEY, ProgressScorer, TrajectoryDataset, filter_dataset
    from torchrl_grrl.data.filter_quality import filter_report, plot_progress
    from torchrl_grrl.value import CategoricalSupport

    require_done(cfg, "train_progress", "filter")
    check = require_progress_check(cfg)
    ds = TrajectoryDataset(dataset_path(cfg))
    if FAILED_ATTEMPT_KEY not in ds.data.keys():
        raise KeyError(f"filter: the demo dataset {dataset_path(cfg)} has no {FAILED_ATTEMPT_KEY!r} column (the "
                       "operator's failed-attempt labels, which collect_demos records): re-record the demos with "
                       "force=[collect_demos].")
    out = stage_dir(cfg, "filter")
    device = torch.device(cfg.device)
    H = int(cfg.chunk_len)
    model = load_model(run_dir(cfg) / "train_progress" / "critic_model.pt").to(device)
    critic = model.qvalue_network(0)
    if model.reads_instruction:  # the instruction is kept per trajectory in the dataset
        critic = with_instructions(critic, ds.instructions())
    scorers = {"distributional": ProgressScorer(critic, chunk_size=H, reading=str(cfg.train_progress.reading),
                                                support=CategoricalSupport(num_atoms=int(cfg.num_atoms)),
                                                device=device)}
    baselines = torch.load(run_dir(cfg) / "train_progress" / "baselines.pt", weights_only=False)
    if baselines:
        reg, scalar, _ = model.progress_baselines()
        if "scalar" in baselines:
            scalar.load_state_dict(baselines["scalar"])
            scorers["scalar"] = ProgressScorer(scalar.to(device), chunk_size=H, device=device).set_keys(
                value="state_action_value")
        if "regression" in baselines:
            reg.load_state_dict(baselines["regression"])
            scorers["regression"] = ProgressScorer(reg.to(device), chunk_size=H, device=device).set_keys(
                value="progress_regression")
    if cfg.filter.model not in scorers:
        raise ValueError(f"filter.model={cfg.filter.model}: train_progress in {run_dir(cfg)} trained no "
                         f"{cfg.filter.model} progress model (it has {', '.join(scorers)}); choose one of those "
                         f"or retrain train_progress with baselines.")
    window = int(cfg.filter.window) if cfg.filter.window is not None else H
    table, table_failed = {}, {}
    for name, scorer in scorers.items():
        scorer(ds, key=f"progress_{name}")
        filter_dataset(ds, horizon=window, delta=float(cfg.filter.delta), progress_key=f"progress_{name}",
                       mask_key=f"suboptimal_{name}", drop_key=f"drop_{name}")
        for labels, into in ((LABEL_KEY, table), (FAILED_ATTEMPT_KEY, table_failed)):
            into[name] = filter_report(ds, drop_key=f"drop_{name}", mask_key=f"suboptimal_{name}", label_key=labels,
                                       label_horizon=int(cfg.filter.label_horizon))
    ds = TrajectoryDataset(dataset_path(cfg))
    teleop = teleop_rows(ds)
    kept = keep_mask(ds, cfg.filter.model)
    examples = []
    for j, i in enumerate(example_trajectories(ds)):
        traj, m = ds.trajectory(i), ds.metadata[i]
        names = {"scalar": "scalar TD3+BC", "regression": "regression t/T"}
        others = {names[n]: traj[f"progress_{n}"] for n in scorers if n != "distributional"}
        plot_progress(out / f"progress_{j}.png", traj["progress_distributional"], retry_keyframes=m.retry_keyframes,
                      labels=traj["suboptimal_label"], flagged=traj[f"suboptimal_{cfg.filter.model}"], others=others,
                      title=f"demo {i} ({'success' if m.success else 'failure: ' + m.extra['failure']}): "
                            f"progress, retry keyframes, labelled mistakes")
        examples.append({"trajectory": i, "success": m.success, "retry_keyframes": list(m.retry_keyframes),
                         "progress": {n: traj[f"progress_{n}"].clone() for n in scorers},
                         "labels": traj["suboptimal_label"].clone(),
                         "flagged": traj[f"suboptimal_{cfg.filter.model}"].clone()})
    save_atomic(examples, out / "progress_examples.pt")
    write_json_atomic(out / "filter_quality.json", {"delta": float(cfg.filter.delta), "window": window,
                                                    "model": cfg.filter.model,
                                                    "label_horizon": int(cfg.filter.label_horizon),
                                                    "models": table, "models_failed_attempt": table_failed,
                                                    "progress_check": {k: check.get(k) for k in (
                                                        "mae_heldout", "threshold", "passed", "episodes")}})
    kept_frac = float(kept.sum()) / max(int(teleop.sum()), 1)
    d, f = table[cfg.filter.model], table_failed[cfg.filter.model]
    return {
        "line": f"kept {kept_frac:.0%} of {int(teleop.sum())} demo steps (δ={cfg.filter.delta}, window {window}); "
                f"{cfg.filter.model} filter P={d['precision']:.2f} R={d['recall']:.2f} F1={d['f1']:.2f} "
                f"AUROC={d['auroc']:.2f} "
                f"(failed attempts: F1={f['f1']:.2f} AUROC={f['auroc']:.2f})",
        "kept_fraction": kept_frac, "model": cfg.filter.model, "window": window, "table": table,
        "table_failed_attempt": table_failed, "examples": len(examples),
    }


def main(argv=None):
    return stage_main("filter", run, argv)


if __name__ == "__main__":
    main()
