"""Stage 8: one self-contained Markdown report (+ PNG plots, GIF videos, ``summary.json``) of the run.

    python -m recipes.shoelace.report [key=value ...]

Reads the stages' outputs and writes into ``<run>/report/``:

* ``report.md``: the results table next to the paper's (45.7 / 61.6 / 72.7 / 83.3) -- per row the
  success over every training seed and fixed layout, a 95% bootstrap interval over seeds and layouts,
  the per-seed rates, for each evaluation pass (ε = 0, sampled ε) -- the paired tests between
  consecutive rows (:mod:`recipes.shoelace.stats`), the stage-wise table and chart, the filter-quality
  tables (all labels; failed-attempt labels), the progress check, the online steering curve and the
  critic re-alignment check, progress curves along example demos, one success and one failure video
  per row, the task settings and the wall time of every stage;
* ``summary.json`` (issue 19, item 8)::

    {"rows": {"all"|"filtered"|"oracle_filtered"|"filtered_mirror"|"steered":
                 {"success": p, "ci95": [lo, hi], "episodes": n, "seeds": k}},
     "paired_p": {"filtered_vs_all": p, "filtered_mirror_vs_filtered": p, "steered_vs_filtered_mirror": p},
     "paired_p_seed_level": {the same keys: the exact permutation test of the per-seed rates;
                             null with one seed on each side},
     "filter": {"auroc_failed_attempt": {"distributional": a, "scalar": a, "regression": a},
                "f1_failed_attempt": {...}, "progress_mae_heldout": e}}

  at ε = 0 (the headline pass); ``episodes`` is the number of evaluation layouts per seed; a row,
  test or figure the run did not produce is ``null`` (never a made-up number);
* ``videos/<row>_success.gif``, ``videos/<row>_failure.gif``: head-camera replays of an evaluation
  episode (the layout re-created from its seed, the recorded actions replayed; state-only policies too);
* ``records.json``: every row's per-layout outcomes (:func:`build_records`), with the run's demo seed,
  layouts and settings -- what :mod:`recipes.shoelace.demo_sets` pools over demo sets, small enough to
  commit with the report (the run directory need not be kept).

Only the run's own outputs are stated. Inputs other helpers' stages write and a run may lack
(``warmup``, ``steer``, ``train_progress/progress_check.json``, ``filter_quality.json``'s
``"models_failed_attempt"``, ``steer/online_curve.json``, ``warmup/realign_check.json``) are reported
as *not run*. The calibration history is hand-written in ``docs/calibration-2026-12.md``.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from recipes.shoelace import stats
from recipes.shoelace.config import STAGES
from recipes.shoelace.rollouts import decode_actions, replay_episode, save_clip_gif, STAGE_FLAG_NAMES, summarize_records
from recipes.shoelace.rundir import PROGRESS_CHECK, read_done, require_done, run_dir, stage_dir, stage_main
from torchrl_grrl.io import savefig_atomic, write_json_atomic, write_text_atomic

PAPER = {"all": 45.7, "filtered": 61.6, "filtered_mirror": 72.7, "steered": 83.3}
ROWS = ("all", "filtered", "oracle_filtered", "filtered_mirror", "steered")
ROW_NAMES = {
    "all": "BC on all demos",
    "filtered": "BC on filtered demos",
    "oracle_filtered": "BC on oracle-filtered demos (ground-truth failed attempts removed)",
    "filtered_mirror": "BC filtered + mirror augmentation",
    "steered": "+ online steering (latent-noise RL)",
}
#: the paired tests of summary.json: (key, row, the row it is read against)
PAIRED = (("filtered_vs_all", "filtered", "all"), ("filtered_mirror_vs_filtered", "filtered_mirror", "filtered"),
          ("steered_vs_filtered_mirror", "steered", "filtered_mirror"))
#: the oracle row is read against plain BC and against the learned filter (report only)
ORACLE_PAIRED = (("oracle_filtered_vs_all", "oracle_filtered", "all"),
                 ("oracle_filtered_vs_filtered", "oracle_filtered", "filtered"))
NOISE_NAMES = {"zero": "ε = 0", "sample": "sampled ε"}
FILTER_MODELS = ("distributional", "scalar", "regression")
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
    return "not run" if x is None else f"{100 * x:.1f}"


def _cell(s):
    return f"{_pct(s['rate'])} [{_pct(s['ci95'][0])}, {_pct(s['ci95'][1])}]"


def _p(x):
    return "not run" if x is None else (f"{x:.3f}" if x >= 0.001 else f"{x:.1e}")


def read_json(path) -> dict | None:
    """The JSON at ``path``, or ``None`` when the file does not exist (an optional input not run)."""
    path = Path(path)
    return json.loads(path.read_text()) if path.is_file() else None


# ----------------------------------------------------------------------------- the rows
def load_rows(cfg) -> dict:
    """Every row's evaluations: ``{row: {"seeds": [...], "passes": {noise: {"records": [per-seed lists],
    "clips": [per-seed clips], "matrix", "rate", "ci95", "per_seed"}}, "source": str}}``.

    Offline rows come from ``evaluate/results.json`` (every seed, every pass), the steered row from
    ``steer/final.json`` (one policy, ε = 0: the predicted noise) when steering ran."""
    run = run_dir(cfg)
    evaluation = json.loads((run / "evaluate" / "results.json").read_text())
    rows = {}
    for variant in [v for v in cfg.train_policy.variants if v in evaluation["policies"]]:
        pol = evaluation["policies"][variant]
        seeds = [int(s) for s in pol["seeds"]]
        passes = {}
        for noise in evaluation["noise"]:
            res = [json.loads((run / pol["seeds"][str(s)]["noise"][noise]["file"]).read_text()) for s in seeds]
            passes[noise] = {"records": [r["episodes"] for r in res], "clips": [r.get("clips") for r in res],
                             "labels": [f"seed {s}, {NOISE_NAMES[noise]}" for s in seeds]}
        rows[variant] = {"seeds": seeds, "passes": passes}
    final = read_json(run / "steer" / "final.json") if read_done(cfg, "steer") else None
    if final is not None:
        rows["steered"] = {"seeds": [int(cfg.seed)], "passes": {"zero": {
            "records": [final["episodes"]], "clips": [final.get("clips")], "labels": ["steered policy, predicted ε"]}}}
    for row in rows.values():
        for ps in row["passes"].values():
            m = stats.success_matrix(ps["records"])
            ps.update(matrix=m, rate=float(m.mean()), ci95=list(stats.bootstrap_ci(m)),
                      per_seed=stats.per_seed_rates(m), layouts=int(m.shape[1]))
    return {"rows": rows, "evaluation": evaluation}


def situations_text(rows: dict, n_eval: int, difficulty: float, pixels: bool = False) -> str:
    """How many distinct episode starts the evaluation layouts are (``situation`` of the records; colour aside)."""
    keys = {r["situation"] for row in rows.values() for ps in row["passes"].values() for recs in ps["records"]
            for r in recs if "situation" in r}
    if not keys:
        return "Distinct layouts: not recorded by this run's evaluation (records without `situation`)."
    # the shoe colour is left out: a state-only policy cannot see it, a camera policy can
    seen = ("apart from the shoe colour (which the cameras also see" if pixels else
            "for a state-only policy (the layouts' fields but the shoe colour")
    text = (f"Distinct layouts: the {n_eval} layouts are {len(keys)} distinct episode starts {seen}; "
            f"`task.difficulty={difficulty}`).")
    if len(keys) < n_eval / 2:
        text += (" **Most layouts repeat another one**: a deterministic policy does the same on repeated layouts, "
                 "so the layout-paired tests below count each start several times and overstate their "
                 "evidence; raise `task.difficulty` for layouts that differ.")
    return text


def episode_starts(recs: list) -> list[tuple]:
    """One seed's episode starts in layout order (the order of the success matrix's columns):
    ``(layout, env_seed)`` per episode, ``env_seed`` ``None`` where the records do not hold it."""
    keyed = [(int(r.get("layout", j)), r.get("env_seed")) for j, r in enumerate(recs)]
    return sorted(keyed, key=lambda k: k[0])


def check_same_starts(rows: dict, row: str, ref: str, noise: str, *, seeds: dict | None = None) -> None:
    """Raise :class:`ValueError` naming the first layout whose episode start differs between the seeds of
    ``row`` and ``ref`` on pass ``noise`` (``seeds``: ``{row name: [seed indices]}`` to check, default all; the
    first checked seed of ``ref`` is the reference): a layout-paired test must pair the same episode starts."""
    picked = {name: list((seeds or {}).get(name, range(len(rows[name]["passes"][noise]["records"]))))
              for name in (ref, row)}
    ref_ps = rows[ref]["passes"][noise]
    reference, ref_label = episode_starts(ref_ps["records"][picked[ref][0]]), ref_ps["labels"][picked[ref][0]]
    for name in (ref, row):
        ps = rows[name]["passes"][noise]
        for i in picked[name]:
            starts = episode_starts(ps["records"][i])
            if starts == reference:
                continue
            if len(starts) != len(reference):
                detail = f"{len(starts)} layouts against {len(reference)}"
            else:
                (lay, got), (ref_lay, want) = next((x, y) for x, y in zip(starts, reference) if x != y)
                detail = (f"layout {lay} starts from env seed {got} there, from {want} in {ref_label}"
                          if lay == ref_lay else f"layout {lay} stands where {ref_label} has layout {ref_lay}")
            raise ValueError(f"report: row {name!r} ({ps['labels'][i]}) was evaluated on other episode starts than "
                             f"row {ref!r} ({ref_label}): {detail}; the paired test of {row!r} against {ref!r} "
                             f"({noise}) would pair different starts. Evaluate both with the same evaluate.seed, "
                             f"evaluate.episodes and evaluate.workers.")


def paired(rows: dict, row: str, ref: str, noise: str = "zero") -> dict | None:
    """:func:`stats.paired_test` of ``row`` against ``ref`` on their common pass ``noise`` (``None``: not run).

    Both rows must have been evaluated on the same episode starts, layout by layout (the records' ``env_seed``;
    :func:`check_same_starts` raises naming the first that differs)."""
    if row not in rows or ref not in rows or noise not in rows[row]["passes"] or noise not in rows[ref]["passes"]:
        return None
    check_same_starts(rows, row, ref, noise)
    a, b = rows[ref]["passes"][noise], rows[row]["passes"][noise]
    return stats.paired_test(a["matrix"], b["matrix"])


def seed_level(rows: dict, row: str, ref: str, noise: str) -> dict | None:
    """:func:`stats.seed_permutation_test` of ``row`` against ``ref`` on pass ``noise``; ``None`` when either
    was not run or there is one seed on each side (nothing to permute)."""
    if paired(rows, row, ref, noise) is None:
        return None
    a, b = (np.atleast_2d(rows[r]["passes"][noise]["matrix"]) for r in (ref, row))
    if a.shape[0] + b.shape[0] < 3:
        return None
    return stats.seed_permutation_test(a, b)


def _seed_p(rows: dict, row: str, ref: str, noise: str) -> str:
    """The seed-level p as a table cell."""
    t = seed_level(rows, row, ref, noise)
    return "n/a (one seed each)" if t is None else f"{_p(t['p'])} (min {_p(t['min_p'])})"


def build_summary(cfg, rows: dict, headline: str, fq: dict | None, check: dict | None) -> dict:
    """``summary.json`` (issue 19, item 8): the headline pass; ``null`` for whatever the run did not produce."""
    out_rows = {}
    for name in ROWS:
        ps = rows.get(name, {}).get("passes", {}).get(headline if name != "steered" else "zero")
        out_rows[name] = ({"success": ps["rate"], "ci95": ps["ci95"], "episodes": ps["layouts"],
                           "seeds": len(ps["records"])} if ps else
                          {"success": None, "ci95": None, "episodes": None, "seeds": None})
    paired_p, seed_p = {}, {}
    for key, row, ref in PAIRED:
        x = "zero" if "steered" in (row, ref) else headline
        t = paired(rows, row, ref, x)
        paired_p[key] = None if t is None else t["p"]
        # the training-seed-level test (the layout-paired one holds the policies fixed)
        ts = seed_level(rows, row, ref, x)
        seed_p[key] = None if ts is None else ts["p"]
    fa = (fq or {}).get("models_failed_attempt") or {}
    def defined(x):  # an AUROC without positive (or negative) labels is undefined (NaN): null, not a number
        return None if x is None or x != x else x

    filt = {"auroc_failed_attempt": {m: defined(fa.get(m, {}).get("auroc")) for m in FILTER_MODELS},
            "f1_failed_attempt": {m: defined(fa.get(m, {}).get("f1")) for m in FILTER_MODELS},
            "progress_mae_heldout": (check or {}).get("mae_heldout")}
    return {"rows": out_rows, "paired_p": paired_p, "paired_p_seed_level": seed_p, "filter": filt}


#: fingerprint keys left out of records.json's ``settings`` (which demo_sets compares between demo sets):
#: the seed is what differs between them, recorded as ``demo_seed``
RECORD_UNSETTINGS = ("seed",)


def stage_commands(done: dict) -> list[str]:
    """The commands that made the stages, in stage order: every invocation of a stage that paused, then the
    one that finished it (each command once)."""
    commands = []
    for d in done.values():
        for c in [i["command"] for i in (d or {}).get("invocations", [])] or [(d or {}).get("command")]:
            if c and c not in commands:
                commands.append(c)
    return commands


def build_records(cfg, rows: dict, evaluation: dict, summary: dict, done: dict) -> dict:
    """``records.json``: per row and pass, per training seed, the 0/1 outcome of every stage flag on every
    layout (layout order), plus what is needed to pool this run with other demo sets::

        {"format": 1, "demo_seed": cfg.seed, "preset": name, "layout_seed": evaluate.seed,
         "env_seeds": [the episode start of layout j], "settings": {"section.field": value},
         "rows": {row: {"seeds": [...], "passes": {noise: {flag: [[0|1 per layout] per seed]}}}},
         "steer_start": {"variant", "seed"}, "summary": summary.json's content,
         "demos": collect_demos' summary, "wall_s": {stage: s}, "commands": [...]}
    """
    from recipes.shoelace.rundir import fingerprint, flat_keys

    first = next(iter(rows.values()))["passes"]
    first_records = next(iter(first.values()))["records"][0]
    env_seeds = [r.get("env_seed") for r in sorted(first_records, key=lambda r: int(r["layout"]))]
    out_rows = {}
    for name, row in rows.items():
        passes = {}
        for noise, ps in row["passes"].items():
            passes[noise] = {flag: stats.success_matrix(ps["records"], flag).astype(int).tolist()
                             for flag in STAGE_FLAG_NAMES}
            for recs in ps["records"]:  # the layouts' starts must be the run's, row by row
                starts = [r.get("env_seed") for r in sorted(recs, key=lambda r: int(r["layout"]))]
                if starts != env_seeds:
                    raise ValueError(f"report: row {name!r} ({noise}) was evaluated on other layouts than the "
                                     f"run's first row; records.json would pair different episode starts.")
        out_rows[name] = {"seeds": list(row["seeds"]), "passes": passes}
    variant, seed = steer_start(cfg)
    settings = {k: v for k, v in flat_keys(fingerprint(cfg, "report")).items() if k not in RECORD_UNSETTINGS}
    return {"format": 1, "demo_seed": int(cfg.seed), "preset": str(cfg.preset_name),
            "layout_seed": int(evaluation["seed"]), "env_seeds": env_seeds, "settings": settings,
            "rows": out_rows, "steer_start": {"variant": variant, "seed": seed}, "summary": summary,
            "demos": done["collect_demos"]["summary"], "wall_s": {s: d["wall_s"] for s, d in done.items() if d},
            "commands": stage_commands(done)}


# ----------------------------------------------------------------------------- videos
def make_videos(cfg, rows: dict, out: Path, *, image_size: int = 128, every: int = 4) -> dict:
    """Per row, a head-camera GIF of one success and one failure (the first found, headline pass and first
    seed first). Returns ``{row: {"success"|"failure": {"file", "source", "layout", "replayed", "bytes"} or None}}``."""
    videos = {}
    (out / "videos").mkdir(exist_ok=True)
    for name, row in rows.items():
        videos[name] = {}
        for kind in ("success", "failure"):
            found = None
            for noise, ps in row["passes"].items():
                for label, clips in zip(ps["labels"], ps["clips"]):
                    if clips and clips.get(kind):
                        found = (label, clips[kind])
                        break
                if found:
                    break
            if found is None:
                videos[name][kind] = None
                continue
            label, clip = found
            frames, outcome = replay_episode(cfg, decode_actions(clip["actions"]), env_seed=int(clip["env_seed"]),
                                             image_size=image_size, every=every)
            rel = f"videos/{name}_{kind}.gif"
            size = save_clip_gif(frames, out / rel, fps=25.0 / every)
            videos[name][kind] = {"file": rel, "source": label, "layout": int(clip["layout"]),
                                  "replayed": outcome["success"] == clip["success"], "bytes": size,
                                  "frames": int(frames.shape[0])}
    return videos


# ----------------------------------------------------------------------------- the report
def steer_start(cfg) -> tuple[str | None, int | None]:
    """``(variant, seed)`` the steer stage records it started from (``start_from`` / ``start_seed``), or Nones."""
    s = (read_done(cfg, "steer") or {}).get("summary", {})
    variant = s.get("start_from") or s.get("variant")
    seed = s.get("start_seed")
    return variant, (int(seed) if seed is not None else None)


def paired_with_start(rows: dict, cfg) -> tuple[str, dict] | None:
    """The steered policy against the very policy it started from (that variant's seed), on the same layouts."""
    variant, seed = steer_start(cfg)
    if "steered" not in rows or variant not in rows or seed not in rows[variant]["seeds"]:
        return None
    ps = rows[variant]["passes"].get("zero")
    if ps is None:
        return None
    i = rows[variant]["seeds"].index(seed)
    check_same_starts(rows, "steered", variant, "zero", seeds={variant: [i]})
    return f"{variant} seed {seed}", stats.paired_test(ps["matrix"][i: i + 1], rows["steered"]["passes"]["zero"]["matrix"])


def build_report(cfg) -> tuple[str, dict, dict, dict]:
    out = stage_dir(cfg, "report")
    run = run_dir(cfg)
    done = {s: read_done(cfg, s) for s in STAGES}
    demos = done["collect_demos"]["summary"]
    filt = done["filter"]["summary"]
    loaded = load_rows(cfg)
    rows, evaluation = loaded["rows"], loaded["evaluation"]
    headline = evaluation["noise"][0]
    fq = read_json(run / "filter" / "filter_quality.json")
    check = read_json(run / "train_progress" / PROGRESS_CHECK)
    # a stage's files count only once it is done (a steer that crashed in its final evaluation left them)
    online = read_json(run / "steer" / "online.json") if done["steer"] else None
    curve = read_json(run / "steer" / "online_curve.json") if done["steer"] else None
    realign = read_json(run / "warmup" / "realign_check.json") if done["warmup"] else None
    summary = build_summary(cfg, rows, headline, fq, check)
    pooled = {n: summarize_records([r for recs in row["passes"][headline if n != "steered" else "zero"]["records"]
                                    for r in recs]) for n, row in rows.items()}

    stage_chart(pooled, out / "stage_success.png")
    if online is not None:
        # the dashed line: the offline policy steering started from (not evaluate's "best"), that very seed's
        # evaluated rate as steer states it; the variant's rate pooled over its seeds only when the seed is unknown
        from recipes.shoelace.steering_setup import start_success

        start_variant, start_seed = steer_start(cfg)
        start_rate = start_success(cfg, start_variant, start_seed) if start_variant and start_seed is not None else None
        if start_rate is None:
            start_rate = pooled.get(start_variant or evaluation["best"], {}).get("success", {}).get("rate")
        online_curve(online, out / "online_success.png", offline_rate=start_rate,
                     final_rate=pooled["steered"]["success"]["rate"] if "steered" in pooled else None)
    if (run / "steer" / "online_curve.png").is_file():
        shutil.copy(run / "steer" / "online_curve.png", out / "online_curve.png")
    progress_pngs = sorted((run / "filter").glob("progress_*.png"))
    for p in progress_pngs:
        shutil.copy(p, out / p.name)
    frames = sorted(list((run / "evaluate").glob("frames_*.png")) + list((run / "steer").glob("frames_*.png")))
    for p in frames:
        shutil.copy(p, out / p.name)
    videos = make_videos(cfg, rows, out)

    n_eval, seeds = int(evaluation["episodes"]), evaluation["seeds"]
    L = []
    L.append(f"# GR-RL on ByteMini-v2 shoe lacing: `{cfg.preset_name}` run `{cfg.run.name}`\n")
    total = sum(d["wall_s"] for d in done.values() if d)
    commands = stage_commands(done)
    if commands:
        L.append("Produced by: " + "; then ".join(f"`{c}`" for c in commands) + f", {_versions_text(done)}.  ")
    L.append(f"Model: `{cfg.model.kind}`, observations: "
             f"{'cameras ' + ', '.join(cfg.env.cameras) + ' + state' if cfg.env.pixels else 'state + privileged (no cameras)'}"
             f", device `{cfg.device}`, seed {cfg.seed}. Stage wall time so far: {total / 60:.1f} min. "
             f"Machine-readable figures: `summary.json`.\n")

    # ---- results
    L.append("## Results\n")
    L.append(f"Every offline row: {len(seeds)} training seed(s) ({', '.join(map(str, seeds))}), each evaluated on the "
             f"same {n_eval} fixed layouts (`evaluate.seed={evaluation['seed']}`; layout j is the same episode "
             f"start for every row and pass), passes: "
             f"{', '.join(NOISE_NAMES[x] for x in evaluation['noise'])}. The steered row is one policy, "
             f"evaluated on the same layouts with its predicted noise. Success in % over seeds x layouts; "
             f"95% interval: percentile bootstrap resampling the seeds, then the layouts (10,000 draws); "
             f"per-seed rates in seed order.\n")
    L.append(situations_text(rows, n_eval, cfg.task.difficulty, pixels=bool(cfg.env.pixels)) + "\n")
    head = "| policy | " + " | ".join(f"success, {NOISE_NAMES[x]} [95% CI] | per seed" for x in evaluation["noise"])
    L.append(head + " | paper success |")
    L.append("|---|" + "---|---|" * len(evaluation["noise"]) + "---|")
    for name in ROWS:
        row = rows.get(name)
        cells = []
        for x in evaluation["noise"]:
            ps = row["passes"].get(x) if row else None
            if ps is None:
                cells += ["not run" if row is None else "ε = 0 only (its noise is predicted)" if name == "steered"
                          else "not evaluated", ""]
            else:
                cells += [f"{_pct(ps['rate'])} [{_pct(ps['ci95'][0])}, {_pct(ps['ci95'][1])}]",
                          " / ".join(_pct(r) for r in ps["per_seed"])]
        L.append(f"| {ROW_NAMES[name]} | " + " | ".join(cells) + f" | {PAPER.get(name, '')} |")
    L.append("")
    L.append("### Paired tests between consecutive rows\n")
    L.append("Per layout, success averaged over a row's seeds; the difference of the two rows averaged over the "
             "layouts; two-sided sign-flip permutation test on the per-layout differences (exact enumeration up "
             f"to {stats.EXACT_MAX} non-zero differences, else 100,000 Monte Carlo sign draws; with one seed per "
             "row this is the exact McNemar test). Significant: p < 0.05. This test holds each row's trained "
             "policies fixed: it says whether *these* policies differ over layouts, not whether retraining with "
             "other seeds would reproduce the difference. The seed-level p counts that: an exact permutation test "
             "of the rows' per-seed rates (every split of the pooled seed rates; with 3 + 3 seeds no data can give "
             "p below 0.1, so it can refute but never confirm at 95%).\n")
    L.append("| comparison | pass | success (%) | difference (points) | layouts that differ | p | verdict | "
             "seed-level p |")
    L.append("|---|---|---|---|---|---|---|---|")
    for key, row, ref in (*PAIRED[:2], *ORACLE_PAIRED, PAIRED[2]):
        passes = ["zero"] if "steered" in (row, ref) else evaluation["noise"]
        for x in passes:
            t = paired(rows, row, ref, x)
            if t is None:
                L.append(f"| {ROW_NAMES[row]} vs {ROW_NAMES[ref]} | {NOISE_NAMES[x]} | not run | | | | | |")
                continue
            a, b = rows[ref]["passes"][x]["rate"], rows[row]["passes"][x]["rate"]
            if t["p"] < 0.05:
                verdict = "**better**, significant" if t["diff"] > 0 else "**worse**, significant"
            else:
                verdict = "no significant difference" + (" (higher)" if t["diff"] > 0 else
                                                           " (lower)" if t["diff"] < 0 else "")
            L.append(f"| {ROW_NAMES[row]} vs {ROW_NAMES[ref]} | {NOISE_NAMES[x]} | {_pct(a)} -> {_pct(b)} | "
                     f"{100 * t['diff']:+.1f} | {t['nonzero']} of {t['layouts']} | {_p(t['p'])} ({t['method']}) | "
                     f"{verdict} | {_seed_p(rows, row, ref, x)} |")
    L.append("")
    if "steered" in rows:
        variant, seed = steer_start(cfg)
        start = (f"`{variant}`" + (f", training seed {seed}" if seed is not None else "")) if variant else \
            "not named in the steer stage's record"
        L.append(f"The steered policy started from: {start} (the steer stage's record); `evaluate` ranked "
                 f"`{evaluation['best']}` best.")
        own = paired_with_start(rows, cfg)
        if own is not None:
            name, t = own
            L.append(f"Against the very policy it started from ({name}, ε = 0, same layouts): difference "
                     f"{100 * t['diff']:+.1f} points, {t['nonzero']} of {t['layouts']} layouts differ, p = "
                     f"{_p(t['p'])} ({t['method']}).")
        L.append("")

    L.append(f"### Stage-wise ({NOISE_NAMES[headline]}, pooled over seeds)\n")
    L.append("A stage column counts the episodes that reached it (picked the correct lace end, threaded the "
             "correct eyelet, handed the end over, pulled it tight, succeeded: the task's reward); Wilson 95% "
             "intervals of the pooled episodes in brackets (they ignore the seed-to-seed spread; the bootstrap "
             "above does not).\n")
    L.append("| policy | " + " | ".join(COLUMN_NAMES[k] for k in STAGE_FLAG_NAMES) + " | successes not pulled tight |")
    L.append("|" + "---|" * (len(STAGE_FLAG_NAMES) + 2))
    for name, s in pooled.items():
        recs = [r for recs in rows[name]["passes"][headline if name != "steered" else "zero"]["records"] for r in recs]
        loose = sum(1 for r in recs if r["success"] and not r["pulled_tight"])
        L.append(f"| {ROW_NAMES[name]} | " + " | ".join(_cell(s[k]) for k in STAGE_FLAG_NAMES)
                 + f" | {loose} of {s['success']['count']} |")
    dr = demos["demo_stage_rates"]
    L.append(f"| *teleoperator (the {demos['demos']} demos)* | "
             + " | ".join(_pct(dr[k if k != 'success' else 'put_down']) for k in STAGE_FLAG_NAMES) + " | |")
    L.append("")
    L.append("![stage-wise success](stage_success.png)\n")
    if all(p["success"]["rate"] == 0 for p in pooled.values()):
        L.append("**No policy completed the task in this run**: every success rate is 0, so the success column "
                 "cannot rank the rows; the earlier stage columns are the only signal.\n")

    # ---- online
    L.append("## Online steering\n")
    if online is None:
        L.append("Steering: not run.\n")
    else:
        eps = online["episodes"]
        k = int(online["episodes_per_round"])
        rate = lambda rs: sum(r["success"] for r in rs) / max(len(rs), 1)  # noqa: E731
        fin = f"{_pct(pooled['steered']['success']['rate'])}%" if "steered" in pooled else "not run"
        L.append(f"{len(eps)} online episodes, {int(cfg.steer.rounds)} rounds of {int(cfg.steer.updates_per_round)} "
                 f"updates every {k} episodes (the paper: 50 updates per 12 episodes); exploration std in noise "
                 f"space {cfg.steer.sigma_init} -> {cfg.steer.sigma_end}. Success of the first round's episodes "
                 f"{_pct(rate(eps[:k]))}%, of the last round's {_pct(rate(eps[-k:]))}%; the steered policy's final "
                 f"evaluation: {fin}.\n")
        L.append("![online success](online_success.png)\n")
    if curve is None:
        L.append("Online curve per round (`steer/online_curve.json`): not run.\n")
    else:
        L.append("Success per round (`steer/online_curve.json`; evaluation success where evaluated):\n")
        L.append("| round | env steps | episodes | success (%) | evaluation success (%) |")
        L.append("|---|---|---|---|---|")
        for i, r in enumerate(curve.get("round", [])):
            ev = (curve.get("eval_success") or [None] * (i + 1))[i]
            L.append(f"| {r} | {curve['env_steps'][i]} | {curve['episodes'][i]} | {_pct(curve['success'][i])} | "
                     f"{'' if ev is None else _pct(ev)} |")
        L.append("")
        if (out / "online_curve.png").is_file():
            L.append("![online curve](online_curve.png)\n")
    if realign is None:
        L.append("Critic re-alignment check (`warmup/realign_check.json`): not run.\n")
    else:
        b, a = realign.get("heldout_loss_before"), realign.get("heldout_loss_after")
        rb, ra = realign.get("heldout_return_loss_before"), realign.get("heldout_return_loss_after")
        if rb is not None and ra is not None:  # judged against the rollouts' own return, a target that does not move
            verdict = "went down" if ra < rb else "did **not** go down"
            mb, ma = realign.get("heldout_value_mae_before"), realign.get("heldout_value_mae_after")
            L.append(f"Critic re-alignment ({realign.get('updates', '?')} updates on the "
                     f"{realign.get('realign_target', 'td')} target) checked on {realign.get('heldout_episodes', '?')} "
                     f"held-out warm-up rollouts ({realign.get('heldout_successes', '?')} successful): cross-entropy to "
                     f"their own discounted return {rb:.4g} before, {ra:.4g} after ({verdict}); mean |value - return| "
                     f"{mb:.3f} -> {ma:.3f}; TD loss against the moving target networks {b:.4g} -> {a:.4g}.\n")
        elif b is None or a is None:  # no rollout was held out: nothing to judge the re-alignment on
            L.append(f"Critic re-alignment ({realign.get('updates', '?')} updates on the "
                     f"{realign.get('realign_target', 'td')} target): unchecked, no held-out warm-up rollouts "
                     "(`warmup.heldout_every=0` or too few episodes).\n")
        else:
            verdict = "went down" if a < b else "did **not** go down"
            L.append(f"Critic re-alignment on held-out warm-up rollouts: loss {b:.4g} before, {a:.4g} after ({verdict}).\n")

    # ---- progress and filter
    L.append("## Progress model and filter quality\n")
    if check is None:
        L.append("Progress check (`train_progress/progress_check.json`): not run.\n")
    else:
        mae = check.get("mae_heldout")
        waived = "" if check.get("passed") or cfg.filter.require_progress_check else \
            " (the filter ran anyway: `filter.require_progress_check=false`)"
        if mae is None:
            L.append("Progress check: **not passed** -- no held-out successful demo to measure it on "
                     f"(`train_progress.heldout_demos` = {cfg.train_progress.heldout_demos}).\n")
        else:
            reading = {"mean": ", ρ the mean of the critic's distribution (the paper's)",
                       "given_success": ", ρ the critic's distribution read given success (its mean above the "
                                        "lowest atom, `train_progress.reading`)"}.get(check.get("reading"), "")
            L.append(f"Progress check on {check.get('episodes', '?')} held-out successful demos (gamma "
                     f"{check.get('gamma', '?')}{reading}): mean absolute error of ρ against the discounted Monte-Carlo "
                     f"success {mae:.4f}, threshold {check.get('threshold', '?')}: "
                     f"{'passed' if check.get('passed') else '**failed**'}{waived}.\n")
    window = filt.get("window", cfg.chunk_len)
    L.append(f"δ = {cfg.filter.delta}, drop window {window} steps; labels dilated over {cfg.filter.label_horizon} "
             f"steps; hindsight copies excluded. The filtered rows use the {filt.get('model', 'distributional')} "
             f"model's drops (`filter.model`); that filter kept {_pct(filt['kept_fraction'])}% of the demo steps.\n")
    tables = [("models", "against all suboptimal labels"),
              ("models_failed_attempt", "against the failed-attempt labels")]
    for key, what in tables:
        table = (fq or {}).get(key)
        if not table:
            L.append(f"Filter quality {what} (`filter_quality.json` `\"{key}\"`): not run.\n")
            continue
        L.append(f"Filter quality {what}:\n")
        L.append("| progress model | precision | recall | F1 | AUROC | flagged steps | labelled steps |")
        L.append("|---|---|---|---|---|---|---|")
        for name, r in table.items():
            L.append(f"| {name} | {r['precision']:.3f} | {r['recall']:.3f} | {r['f1']:.3f} | {r['auroc']:.3f} | "
                     f"{r['flagged']} | {r['positives']} of {r['steps']} |")
        L.append("")
    L.append("Progress ρ along example demonstrations (dashed: retry keyframes; red: labelled mistakes; "
             "ticks: steps the filter flags):\n")
    for p in progress_pngs:
        L.append(f"![{p.stem}]({p.name})\n")

    # ---- videos
    L.append("## Videos\n")
    L.append("Head camera, one success and one failure per row: the evaluation episode's layout re-created from "
             "its seed and its recorded actions replayed (also for policies that read no camera; fast rendering, "
             f"every 4th step).\n")
    L.append("| policy | success | failure |")
    L.append("|---|---|---|")
    for name, v in videos.items():
        cells = []
        for kind in ("success", "failure"):
            c = v[kind]
            if c is None:
                cells.append(f"no {kind} in its evaluations")
            else:
                note = "" if c["replayed"] else " (**the replay's outcome differs from the evaluation's**)"
                cells.append(f"![{name} {kind}]({c['file']}) {c['source']}, layout {c['layout']}{note}")
        L.append(f"| {ROW_NAMES[name]} | " + " | ".join(cells) + " |")
    L.append("")
    if frames:
        for p in frames:
            L.append(f"![{p.stem}]({p.name})\n")

    # ---- settings
    L.append("## Task settings and demonstrations\n")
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
    first = cfg.train_policy.variants[0]
    if first in pooled:
        bc = pooled[first]["success"]["rate"]
        if bc == 0:
            L.append(f"In this run *{ROW_NAMES[first]}* completed no episode (0%).\n")
        elif bc >= 0.9:
            L.append(f"In this run *{ROW_NAMES[first]}* succeeded in {_pct(bc)}% of the episodes: near the "
                     "ceiling, so later rows have little room to show.\n")
        else:
            L.append(f"In this run *{ROW_NAMES[first]}* succeeded in {_pct(bc)}% of the episodes, inside the range "
                     "where later rows can show an improvement.\n")
    L.append("How these values were chosen (hand-written, dated, with the commands behind each figure; not "
             "figures of this run): `docs/calibration-2026-12.md`.\n")

    L.append("## Stages\n")
    L.append("| stage | wall time (s) | summary |")
    L.append("|---|---|---|")
    for s in STAGES:
        d = done[s]
        if d:
            L.append(f"| {s} | {d['wall_s']:.0f} | {d['line']} |")
        elif s != "report":
            L.append(f"| {s} | | not run |")
    L.append(f"| **total** | **{total:.0f}** ({total / 60:.1f} min) | sum of the stage wall times |")
    L.append("")
    records = build_records(cfg, rows, evaluation, summary, done)
    return "\n".join(L) + "\n", summary, videos, records


#: stages the report cannot do without; warm-up and steering are reported as "not run" when missing
REQUIRED = ("collect_demos", "train_progress", "filter", "train_policy", "evaluate")


def run(cfg) -> dict:
    for s in REQUIRED:
        require_done(cfg, s, "report")
    text, summary, videos, records = build_report(cfg)
    out = stage_dir(cfg, "report")
    write_json_atomic(out / "summary.json", summary)
    write_json_atomic(out / "records.json", records)
    path = out / "report.md"
    write_text_atomic(path, text)
    parts = ", ".join(f"{k} {_pct(r['success'])}%" for k, r in summary["rows"].items() if r["success"] is not None)
    return {"line": f"report at {path} (success: {parts})", "report": str(path),
            "success": {k: r["success"] for k, r in summary["rows"].items()}, "paired_p": summary["paired_p"]}


def main(argv=None):
    return stage_main("report", run, argv)


if __name__ == "__main__":
    main()
