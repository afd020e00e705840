"""Stage 8: one self-contained Markdown report (+ PNG plots) of the run.

    python -m recipes.shoelace.report [key=value ...]

Reads every stage's outputs and writes ``<run>/report/report.md`` with: the success table of every
stage next to the paper's (45.7 / 61.6 / 72.7 / 83.3), the stage-wise success chart, progress
curves along example demonstrations with their retry keyframes, the online success curve
(per-episode dots and a moving average), the filter-quality table, the task calibration, frame
strips of rollouts (pixel mode) and the wall time of every stage. It states the numbers the run
produced and says plainly where a stage did not improve on the previous one.
"""
from __future__ import annotations

import json
import shutil

from recipes.shoelace.config import STAGES
from recipes.shoelace.rollouts import STAGE_FLAG_NAMES
from recipes.shoelace.rundir import read_done, require_done, run_dir, stage_dir, stage_main
from torchrl_grrl.io import savefig_atomic, write_text_atomic

PAPER = {"all": 45.7, "filtered": 61.6, "filtered_mirror": 72.7, "steered": 83.3}
ROW_NAMES = {
    "all": "BC on all demos",
    "filtered": "BC on filtered demos",
    "filtered_mirror": "BC filtered + mirror augmentation",
    "steered": "+ online steering (latent-noise RL)",
}
COLUMN_NAMES = {"picked": "picked lace", "threaded": "threaded eyelet", "handed_over": "handed over",
                "pulled_tight": "pulled tight", "success": "success"}


def _versions_text(done: dict) -> str:
    """The package versions the stages ran with, one set or per stage where they differ."""
    sets = {}
    for stage, d in done.items():
        if d:
            v = d.get("versions")
            key = ", ".join(f"{k} {x}" for k, x in v.items()) if v else "versions not recorded"
            sets.setdefault(key, []).append(stage)
    if len(sets) == 1:
        return f"with {next(iter(sets))}"
    return "with " + "; ".join(f"{k} ({', '.join(st)})" for k, st in sets.items())


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path):
    savefig_atomic(fig, path, dpi=110)
    _plt().close(fig)


def stage_chart(rows: dict, path) -> None:
    """Grouped bars: per policy, the rate of every stage with its Wilson interval."""
    import numpy as np

    plt = _plt()
    names = list(rows)
    x = np.arange(len(STAGE_FLAG_NAMES))
    w = 0.8 / max(len(names), 1)
    fig, ax = plt.subplots(figsize=(8, 3.4))
    for i, name in enumerate(names):
        s = rows[name]
        rate = np.array([s[k]["rate"] for k in STAGE_FLAG_NAMES]) * 100
        lo = np.array([s[k]["ci95"][0] for k in STAGE_FLAG_NAMES]) * 100
        hi = np.array([s[k]["ci95"][1] for k in STAGE_FLAG_NAMES]) * 100
        ax.bar(x + (i - (len(names) - 1) / 2) * w, rate, w, yerr=[rate - lo, hi - rate], capsize=2,
               label=ROW_NAMES.get(name, name))
    ax.set_xticks(x, [COLUMN_NAMES[k] for k in STAGE_FLAG_NAMES])
    ax.set_ylabel("episodes (%)")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=7)
    ax.set_title("stage-wise success (95% Wilson intervals)", fontsize=9)
    fig.tight_layout()
    _save(fig, path)


def online_curve(online: dict, path, *, offline_rate: float | None, final_rate: float | None) -> None:
    """Per-episode success dots and a moving average over one round of episodes."""
    import numpy as np

    plt = _plt()
    eps = online["episodes"]
    y = np.array([float(r["success"]) for r in eps])
    x = np.arange(1, len(y) + 1)
    k = max(int(online.get("episodes_per_round", 1)), 1)
    fig, ax = plt.subplots(figsize=(8, 3))
    jitter = (np.random.default_rng(0).random(len(y)) - 0.5) * 0.06
    ax.plot(x, y * 100 + jitter * 100, "o", ms=3, alpha=0.5, color="tab:blue", label="episode (success=100)")
    if len(y):
        ma = np.array([y[max(0, i - k + 1): i + 1].mean() for i in range(len(y))]) * 100
        ax.plot(x, ma, color="tab:blue", lw=2, label=f"success, moving average ({k} episodes)")
        picked = np.array([float(r["picked"]) for r in eps])
        mp = np.array([picked[max(0, i - k + 1): i + 1].mean() for i in range(len(y))]) * 100
        ax.plot(x, mp, color="tab:purple", lw=1, alpha=0.7, label=f"picked the lace, moving average")
    for ev in online.get("evals", []):
        ax.plot(ev["episodes_seen"], ev["summary"]["success"]["rate"] * 100, "s", color="tab:green", ms=5)
    if online.get("evals"):
        ax.plot([], [], "s", color="tab:green", label="periodic evaluation")
    if offline_rate is not None:
        ax.axhline(offline_rate * 100, color="tab:orange", ls="--", lw=1, label="offline policy (evaluation)")
    if final_rate is not None:
        ax.axhline(final_rate * 100, color="tab:green", ls=":", lw=1, label="steered policy (final evaluation)")
    ax.set_xlabel("online episode")
    ax.set_ylabel("success (%)")
    ax.set_ylim(-8, 108)
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title("online steering: success per episode", fontsize=9)
    fig.tight_layout()
    _save(fig, path)


def _pct(x):
    return f"{100 * x:.1f}"


def _cell(s):
    return f"{_pct(s['rate'])} [{_pct(s['ci95'][0])}, {_pct(s['ci95'][1])}]"


def build_report(cfg) -> tuple[str, dict]:
    out = stage_dir(cfg, "report")
    run = run_dir(cfg)
    done = {s: read_done(cfg, s) for s in STAGES}
    demos = done["collect_demos"]["summary"]
    filt = done["filter"]["summary"]
    evaluation = json.loads((run / "evaluate" / "results.json").read_text())
    final = json.loads((run / "steer" / "final.json").read_text())
    online = json.loads((run / "steer" / "online.json").read_text())
    rows = {v: evaluation["policies"][v]["summary"] for v in cfg.train_policy.variants}
    rows["steered"] = final["summary"]
    best = evaluation["best"]
    n_eval = int(cfg.evaluate.episodes)

    stage_chart(rows, out / "stage_success.png")
    online_curve(online, out / "online_success.png", offline_rate=rows[best]["success"]["rate"],
                 final_rate=rows["steered"]["success"]["rate"])
    progress_pngs = sorted((run / "filter").glob("progress_*.png"))
    for p in progress_pngs:
        shutil.copy(p, out / p.name)
    frames = sorted(list((run / "evaluate").glob("frames_*.png")) + list((run / "steer").glob("frames_*.png")))
    for p in frames:
        shutil.copy(p, out / p.name)

    L = []
    L.append(f"# GR-RL on ByteMini-v2 shoe lacing: `{cfg.preset_name}` run `{cfg.run.name}`\n")
    total = sum(d["wall_s"] for d in done.values() if d)
    commands = []
    for d in done.values():
        if d and d.get("command") and d["command"] not in commands:
            commands.append(d["command"])
    if commands:
        L.append("Produced by: " + "; then ".join(f"`{c}`" for c in commands) + f", {_versions_text(done)}.  ")
    L.append(f"Model: `{cfg.model.kind}`, observations: "
             f"{'cameras ' + ', '.join(cfg.env.cameras) + ' + state' if cfg.env.pixels else 'state + privileged (no cameras)'}"
             f", device `{cfg.device}`, seed {cfg.seed}. Stage wall time so far: {total / 60:.1f} min.\n")

    L.append("## Success of every stage\n")
    L.append(f"{n_eval} evaluation episodes per policy, the same fixed seeds (`evaluate.seed={cfg.evaluate.seed}`) "
             f"for every row; rates in %, 95% Wilson intervals in brackets. A stage column counts the episodes "
             "that reached it (picked the correct lace end, threaded the correct eyelet, handed the end over, "
             "pulled it tight, succeeded). Success is the task's reward: the correct end threaded through the "
             "correct eyelet and the lace at rest on the table with no gripper holding it -- it does not need the "
             "hand-over or the pull, so a policy that lets go right after threading can succeed with those "
             "columns at 0.\n")
    head = "| policy | " + " | ".join(COLUMN_NAMES[k] for k in STAGE_FLAG_NAMES) + " | paper success |"
    L.append(head)
    L.append("|" + "---|" * (len(STAGE_FLAG_NAMES) + 2))
    for name, s in rows.items():
        L.append(f"| {ROW_NAMES.get(name, name)} | " + " | ".join(_cell(s[k]) for k in STAGE_FLAG_NAMES)
                 + f" | {PAPER.get(name, '')} |")
    dr = demos["demo_stage_rates"]
    L.append(f"| *teleoperator (the {demos['demos']} demos)* | "
             + " | ".join(_pct(dr[k if k != 'success' else 'put_down']) for k in STAGE_FLAG_NAMES) + " | |")
    L.append("")
    L.append("![stage-wise success](stage_success.png)\n")

    L.append("### What improved and what did not\n")
    order = list(rows)
    # each offline row against the one before it; the steered policy against the policy it steered
    pairs = [(p, c) if c != "steered" else (best, c) for p, c in zip(order, order[1:])]
    for prev, cur in pairs:
        a, b = rows[prev]["success"], rows[cur]["success"]
        overlap = not (b["ci95"][0] > a["ci95"][1] or a["ci95"][0] > b["ci95"][1])
        if b["rate"] > a["rate"]:
            verdict = "improved on"
        elif b["rate"] == a["rate"]:
            verdict = "did **not** improve on"
        else:
            verdict = "did **not** improve on (it is worse than)"
        sig = " (the intervals overlap: not a significant difference at this sample size)" if overlap else ""
        earlier = [f"{COLUMN_NAMES[k]} {_pct(rows[prev][k]['rate'])}% -> {_pct(rows[cur][k]['rate'])}%"
                   for k in STAGE_FLAG_NAMES[:-1] if rows[prev][k]["rate"] or rows[cur][k]["rate"]]
        more = f"; earlier stages: {', '.join(earlier)}" if earlier else ""
        L.append(f"- *{ROW_NAMES.get(cur, cur)}* {verdict} *{ROW_NAMES.get(prev, prev)}*: "
                 f"success {_pct(a['rate'])}% -> {_pct(b['rate'])}%{sig}{more}.")
    if all(r["success"]["rate"] == 0 for r in rows.values()):
        L.append("- **No policy completed the task in this run**: every success rate is 0, so the success "
                 "column cannot rank the stages; the earlier stage columns (picked, threaded, ...) are the "
                 "only signal. See *Calibration* below.")
    L.append(f"- The online stage steered the best offline policy, `{best}`.")
    L.append("")

    L.append("## Online steering\n")
    eps = online["episodes"]
    k = int(online["episodes_per_round"])
    rate = lambda rs: sum(r["success"] for r in rs) / max(len(rs), 1)  # noqa: E731
    L.append(f"{len(eps)} online episodes, {int(cfg.steer.rounds)} rounds of {int(cfg.steer.updates_per_round)} "
             f"updates every {k} episodes (the paper: 50 updates per 12 episodes); exploration std in noise space "
             f"{cfg.steer.sigma_init} -> {cfg.steer.sigma_end}. Success of the first round's episodes "
             f"{_pct(rate(eps[:k]))}%, of the last round's {_pct(rate(eps[-k:]))}%; the steered policy's final "
             f"evaluation: {_pct(rows['steered']['success']['rate'])}% (offline `{best}`: "
             f"{_pct(rows[best]['success']['rate'])}%).\n")
    L.append("![online success](online_success.png)\n")

    L.append("## Progress model and filter quality\n")
    L.append(f"δ = {cfg.filter.delta}, window H = {cfg.chunk_len}; labels (the simulator's ground truth of "
             f"the operator's suboptimal steps) dilated over {cfg.filter.label_horizon} steps; hindsight copies "
             f"excluded. The distributional filter kept {_pct(filt['kept_fraction'])}% of the demo steps.\n")
    L.append("| progress model | precision | recall | F1 | AUROC | flagged steps | labelled steps |")
    L.append("|---|---|---|---|---|---|---|")
    for name, r in filt["table"].items():
        L.append(f"| {name} | {r['precision']:.3f} | {r['recall']:.3f} | {r['f1']:.3f} | {r['auroc']:.3f} | "
                 f"{r['flagged']} | {r['positives']} of {r['steps']} |")
    L.append("")
    ex_path = run / "filter" / "progress_examples.pt"
    if ex_path.is_file():
        import torch

        examples = torch.load(ex_path, weights_only=False)
        spans = [float(e["progress"]["distributional"].max() - e["progress"]["distributional"].min())
                 for e in examples]
        if spans and max(spans) < 2 * float(cfg.filter.delta):
            L.append(f"**The distributional progress critic did not learn state-dependent progress in this run**: "
                     f"along the example demonstrations ρ spans at most {max(spans):.3f} (less than 2δ), so the "
                     f"δ-drop filter flags (almost) nothing and *BC on filtered demos* trains on (almost) the same "
                     f"steps as *BC on all demos*. Its chunk targets are right (the terminal reward reaches the "
                     f"last heads) but its predictions stay near the mean; the regression baseline, trained on the "
                     f"same data, does rise along the demos.\n")
    L.append("Progress ρ along example demonstrations (dashed: retry keyframes; red: labelled mistakes; "
             "ticks: steps the filter flags):\n")
    for p in progress_pngs:
        L.append(f"![{p.stem}]({p.name})\n")

    L.append("## Rollouts\n")
    if frames:
        for p in frames:
            L.append(f"![{p.stem}]({p.name})\n")
    else:
        L.append("This preset is **state-only** (`env=state`: proprioception + privileged lace/eyelet facts, "
                 "nothing rendered), so there are no camera frames to show. `preset=full` (cameras) writes "
                 "frame strips of the first evaluation episode of every policy here.\n")

    L.append("## Calibration\n")
    t, n = cfg.task, cfg.teleop
    L.append(f"Task: `difficulty={t.difficulty}`, `target_eyelets={list(t.target_eyelets)}`, "
             f"`target_ends={list(t.target_ends)}`, `max_steps={t.max_steps}`, "
             f"`eyelet_radius={t.eyelet_radius}`, `grasp_capture={t.grasp_capture}`. Teleoperator noise: "
             f"hesitation {n.hesitation_prob}, speed {list(n.speed_range)}, jitter {n.jitter} m, miss "
             f"{n.miss_prob} (offset {n.miss_offset} m), drop {n.drop_prob}, unrecoverable {n.fail_prob}.\n")
    L.append(f"Demonstrations: {demos['demos']} episodes, {_pct(demos['demo_success'])}% successful, "
             f"{demos['demo_steps']} steps, {demos['retry_keyframes']} retry keyframes, "
             f"{_pct(demos['suboptimal_fraction'])}% of the steps labelled suboptimal, "
             f"{demos['hindsight_failures']} hindsight failures added.\n")
    L.append(CALIBRATION_NOTE)
    bc = rows[order[0]]["success"]["rate"]
    if bc == 0:
        L.append(f"**In this run plain BC (*{ROW_NAMES[order[0]]}*) completed no episode (0%)**: the "
                 "calibration target (plain BC neither near 0% nor near 100%) was not reached; the per-stage "
                 "columns show how far the policies get.\n")
    elif bc >= 0.9:
        L.append(f"In this run plain BC succeeded in {_pct(bc)}% of the episodes: near the ceiling, so later "
                 "stages have little room to show; raise `task.difficulty` or the operator noise.\n")
    else:
        L.append(f"In this run plain BC succeeded in {_pct(bc)}% of the episodes, inside the range where the "
                 "later stages can show an improvement.\n")

    L.append("## Stages\n")
    L.append("| stage | wall time (s) | summary |")
    L.append("|---|---|---|")
    for s in STAGES:
        d = done[s]
        if d:
            L.append(f"| {s} | {d['wall_s']:.0f} | {d['line']} |")
    L.append(f"| **total** | **{total:.0f}** ({total / 60:.1f} min) | sum of the stage wall times |")
    L.append("")
    return "\n".join(L) + "\n", rows


CALIBRATION_NOTE = (
    "How the knobs were chosen (measured on the 2-core CPU while calibrating, 20 fixed-seed episodes per "
    "setting, see the comments in `recipes/conf/config.yaml` and `recipes/conf/model/mlp.yaml`): with the "
    "default task (`difficulty=0.5`, eyelets 1-4) the demos succeed about half of the time; `difficulty=0` with "
    "one target eyelet (2) raises demo success to 70-90% and makes layouts repeatable (only the shoe size, "
    "colour and the lace end vary). Operator pauses, drops and fumbles are calibrated down (a pause in the demos "
    "is a state BC can stall in) while the missed insertions (retries) stay for the filter to find. Plain BC, in "
    "the order the fixes were found: absolute wrist-pose targets left it 1-3 cm off (it never grasped), so "
    "targets are relative to the measured pinch pose (`model.relative_actions=measured`); with the last command "
    "as an input it copied that command and froze (picked the lace in 0% of the episodes, 90-100% without: "
    "`model.command_features=false`); executing 5 of the 10 steps of each chunk made every pause a fixed point "
    "(threaded 0%), executing whole chunks (`executor.execute_steps=10`) threaded 0-55% in calibration runs (most 15-30%); "
    "an exponential moving average of the weights (`train_policy.ema_decay`) did not clearly narrow the "
    "spread between training seeds (picked 30-100% with it, 25-100% without). Threading was fragile with 150 "
    "demos (0-55% threaded across trainings); 300 demos and 8000 BC steps threaded 30-70%, but success stayed "
    "at 0-15% in five trainings: BC rarely completed the hand-over (traced episodes: the receiving arm shut its "
    "jaws 1-2 cm above the end that came through, where the operator descends to 2 mm, and took nothing). The "
    "grasp wants millimetre precision: 3 mm of slowly varying offset on the operator's commanded pinch (a scratch "
    "DART-style test) cut its own hand-overs from 94% to 44% of 16 episodes. A forgiving grasp "
    "(`task.grasp_capture=0.015`: closed jaws take a lace segment within 1.5 cm of the pinch point) lifted plain "
    "BC to 0, 40 and 70% success with 300 demos and 30 and 60% with 150 (20 episodes each), so the preset "
    "records 150. Training seeds still swing the rate by tens of points, and most successes let go right "
    "after threading (the inserter opens, the threaded lace comes to rest); a hand-over followed by a pull "
    "rarely finishes within `task.max_steps`. The progress critic needs "
    "`train_progress.alpha` far below TD3+BC's 2.5 on this sparse 400-step task: with 2.5 the actor leaves the "
    "data and ρ rises to 0.7-0.8 everywhere; with 0.05 and a critic initialised at value 0, ρ follows the "
    "demos' discounted success. With `gamma=0.99` that is only ~0.05 in mid-episode (0.99^230), so a drop of "
    "δ=0.05 cannot happen there; `gamma=0.998` lifts mid-episode ρ to ~0.4, but the δ-drop filter still "
    "misses the operator's mistakes (AUROC 0.47): the hindsight failures are exact prefixes of successful "
    "demos, so the critic lowers the whole prefix instead of the failed attempt, and ρ rises at the retry "
    "keyframe rather than dropping at the mistake.\n"
)


def run(cfg) -> dict:
    for s in ("collect_demos", "train_progress", "filter", "train_policy", "evaluate", "warmup", "steer"):
        require_done(cfg, s, "report")
    text, rows = build_report(cfg)
    path = stage_dir(cfg, "report") / "report.md"
    write_text_atomic(path, text)
    parts = ", ".join(f"{k} {100 * r['success']['rate']:.0f}%" for k, r in rows.items())
    return {"line": f"report at {path} (success: {parts})", "report": str(path),
            "success": {k: r["success"]["rate"] for k, r in rows.items()}}


def main(argv=None):
    return stage_main("report", run, argv)


if __name__ == "__main__":
    main()
