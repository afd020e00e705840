# @package _global_
# study: the issue-19 evaluation protocol on the 2-core CPU -- state observations, MLP chunk models (as quick),
# every offline row trained with 3 seeds and evaluated on 100 fixed layouts at ε = 0 and with sampled ε;
# report.md + summary.json + videos in runs/study/report/ (committed copy: docs/reports/study/).
#
# Resumable and run in parts (each part <= 90 min on the idle 2-core machine, all parts <= 3 h); every part
# is the same preset, so each one resumes what the last left (done stages are skipped, an interrupted stage
# resumes from its checkpoints / per-(variant, seed, noise) evaluation files):
#   part 1: python -m recipes.shoelace.pipeline preset=study stages=[collect_demos,train_progress,filter,train_policy]
#   part 2: python -m recipes.shoelace.pipeline preset=study stages=[evaluate] evaluate.time_limit_min=80
#           (ε = 0 passes of all 12 policies first, then sampled ε; stops resumably after ~80-85 min)
#   part 3: python -m recipes.shoelace.pipeline preset=study stages=[evaluate,warmup,steer,report]
#           (the rest of the sampled-ε passes, warm-up, steering, its final evaluation, the report and its videos)
# evaluate.time_limit_min changes how much one invocation does, not what it produces (not in the fingerprint).
# Over demo sets: the same parts with seed=k run.name=study_seed<k> for each set (its own demos), then
#   python -m recipes.shoelace.demo_sets runs/study_seed0 runs/study_seed1 --out runs/study_sets
# pools them (docs/sweeps.md): a row of one run carries its demo set's variance, which its 3 seeds do not see.
# Budget measured 2026-12-17/18 at difficulty 0.2 (docs/reports/study/README.md; load 2-3 throughout): part 1
# 29.5 min (collect_demos 352 s, train_progress 193 s, filter 45 s, 12 BC trainings 911 s); evaluation in the
# process pool ~4.1 min per policy and 100 layouts at load ~3 (~2.5 min near idle, the last sampled passes;
# most episodes run to the 500-step limit), 24 evaluations 89.5 min; warm-up (48 episodes) 294 s, steering with
# its final evaluation 413 s, the report with its videos 41 s. In all 126 min of stage time: the three parts
# above fit 90 min each. Rerun 2026-12-18 with goal features (docs/reports/study, demos adopted from the run above):
# part 1 without collect_demos 20.8 min, part 2 81.5 min (beside another job for its first 40 min), part 3 28.1 min.
# Rerun 2026-12-18 (session 16, ρ read given success, docs/reports/study): parts 20.3, 80.3 and 40.3 min.
preset_name: study      # names the run directory (runs/study)

task:                   # jittered shoe pose and lace (5% crossed ends, ~6% shoes that need moving): at difficulty 0
  difficulty: 0.2       # the 100 layouts were 6 starts (size x end) and each policy did the same on all of a start;
                        # the teleoperator's demos still succeed 90% (150 demos, 2026-12-17, docs/calibration-2026-12.md)

collect_demos:          # slot (envs / progress helpers): demos for the study; quick's 150 until set
  num_demos: 150

train_progress:         # twice quick's Monte-Carlo critic (the error curve was flat past 1500 updates at hindsight
  steps: 3000           # weight 0.3; not yet measured at 3000) and more held-out demos for the check
  mc_warmstart: 3000
  heldout_demos: 15

filter:
  # the progress check gates the filter (the default). Read as the distribution's mean ρ missed it on the study's
  # demos (held-out MAE 0.053-0.068); read given success (train_progress.reading, the default since 2026-12-18)
  # it passed on them: 0.034 (docs/reports/study, 2026-12-18, session 16). The preset waived the check until then.
  require_progress_check: true

train_policy:
  seeds: [0, 1, 2]      # training seeds per offline row (>= 3): per-seed rates and the bootstrap over seeds

evaluate:
  episodes: 100         # fixed layouts per policy (>= 100), the same for every row and pass
  noise: [zero, sample] # both evaluation passes: ε = 0 (the headline, summary.json) and sampled ε

warmup:                 # every offline-trained policy (4 variants x 3 seeds) rolled out 8 times at sigma 0.2: at 0.5
  episodes: 96          # 49 rollouts held no success (threaded 16%), at 0.2 99 rollouts held 2 (threaded 32%)
  sigma: 0.2            # (docs/calibration-2026-12.md, session 13; ~10 min of rollouts)
  realign_target: return  # the critic fitted to the rollouts' own return: held-out value error 0.458 -> 0.019
                          # (TD target: 0.458 -> 0.450), measured on the same rollouts

steer:                  # exploration and trust region at the warm-up's scale; 8 rounds of 8 episodes (the paper: 12)
  sigma_init: 0.2
  sigma_end: 0.1
  trust_scale: 0.2
  rounds: 8
  episodes_per_round: 8
