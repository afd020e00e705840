# GR-RL on the ByteMini-v2 shoe-lacing task: one config for every stage.
# Run:  python -m recipes.shoelace.pipeline [preset=full] [key=value ...]
# The values below are the `quick` preset (2-core CPU, state observations, small MLPs);
# preset/full.yaml overrides them for a GPU run with cameras and the GR-RL transformer.
# Field types and ranges: recipes/shoelace/config.py; how the values were chosen: docs/calibration-2026-12.md.
defaults:
  - _self_              # this file first: the groups and the preset below override its values
  - env: state          # observation mode: state (state + privileged) | pixels (cameras + state)
  - model: mlp          # mlp (MLP chunk models) | grrl (the GR-RL mixture-of-transformers)
  - task: shoelace      # the task, the teleoperator and where the robot's facts come from
  - preset: quick       # quick | full: a named bundle of overrides, applied last

run:
  name: ${preset_name}  # run directory name: outputs go to <root>/<name>/<stage>/
  root: runs            # parent folder of all run directories (relative to the working dir)
  upstream: null        # a run directory whose finished stages before the first of `stages` are copied in (sweep jobs share one run's demos, critic and filter; docs/sweeps.md)
preset_name: quick      # set by the preset; names the default run directory
device: cpu             # torch device for training and inference (cpu, cuda, cuda:0, ...)
seed: 0                 # global seed (torch, demo seeds, evaluation seeds derive from it)
force: []               # stages to redo even if done: true/all, or a list like [filter, train_policy]
stages: [collect_demos, train_progress, filter, train_policy, evaluate, warmup, steer, report]  # what `pipeline` runs, in order
logger: csv             # TorchRL logger: csv | tensorboard | wandb
torch_threads: 1        # torch intra-op threads per process (1: leave the cores to the env workers)
chunk_len: 10           # action-chunk length H (the paper's k); also the filter window
num_atoms: 51           # atoms of every categorical critic on [0, 1]
gamma: 0.998            # discount of the progress critic and the online critic (0.99^300 = 0.05: progress would not reach mid-episode)

collect_demos:
  num_demos: 150        # teleoperated episodes to record
  workers: 2            # processes that run the simulator + operator in parallel
  checkpoint_every: 4   # episodes appended to the dataset per atomic write (resume granularity)
  max_steps: 700        # the operator's time budget per demo (steps; null: task.max_steps, the policies' limit): at 500, 13% of the demos timed out mid-retry and the progress check missed (docs/calibration-2026-12.md)

collector:              # where the rollout stages (collect_demos, evaluate, warmup, steer) run their simulators: docs/ray.md
  backend: local        # local (processes on this machine) | ray (tasks and TorchRL's RayCollector on a Ray cluster; same episodes)
  ray_address: auto     # backend=ray: auto (RAY_ADDRESS, else the cluster `ray start` made on this machine) | local (start one here) | <head>:6379
  ray_num_cpus_per_worker: 1  # CPUs Ray reserves per remote worker: an episode task (collect_demos, evaluate) or a collector actor (warmup, steer)
  ray_connect_timeout_s: 10   # an address that does not answer within this many seconds is an error, not a hang

data:
  source: teleop        # where collect_demos gets the demos: teleop (the scripted operator records them) | lerobot:<path> (import a LeRobot v3 dataset from disk with the recipe's keys, docs/lerobot.md)

train_progress:
  steps: 1500           # gradient steps of the categorical critic (the first mc_warmstart of them Monte-Carlo)
  batch_slices: 8       # slices per batch
  slice_len: 16         # steps per slice (every step is a chunk start)
  lr: 0.001             # Adam learning rate
  tau: 0.05             # target-network soft-update rate (fast targets: few steps to propagate the terminal reward)
  alpha: 0.05           # TD3+BC alpha: weight of the Q term against the BC term
  policy_noise: 0.01    # std of the target-policy smoothing noise (raw action units: m, rad)
  noise_clip: 0.02      # clip of that noise
  bootstrap: data       # critic target's next chunk: data (SARSA: the dataset's own next chunk) | actor (the paper's TD3+BC: target actor)
  target_ensemble: mean # how the bootstrap reduces the critic ensemble: mean (mixture of the members) | min (lowest-mean member, the paper's)
  hindsight_weight: 0.0 # loss weight of a hindsight failure's step against a demo's step (every step weighs the same at 1)
  reading: given_success  # how ρ reads the critic's distribution, in the check and the filter: given_success (its mean above the lowest atom: the time still to go if the episode succeeds) | mean (the paper's expected discounted success); measured on the quick and a study demo set, docs/calibration-2026-12.md (session 15)
  mc_warmstart: 1500    # of the `steps` updates, the first this many regress the critic on the data's discounted return (Monte-Carlo warm start)
  baseline_steps: null  # gradient steps of each ablation baseline (scalar TD3+BC, regression); null: = steps (equal budget); 0 skips them
  heldout_demos: 10     # successful demos left out of training for the progress check (at most half the successful ones)
  mae_threshold: 0.05   # the check passes when mean |ρ_t - γ^(T-1-t)| over those demos' steps is at most this
  checkpoint_every: 500 # steps between checkpoints

filter:
  delta: 0.05           # δ: a sample is suboptimal when progress drops by more than this within its chunk window
  label_horizon: 10     # ground-truth labels are dilated over this many steps for the quality table
  require_progress_check: true  # refuse to filter when the critic failed train_progress's held-out check (false: filter anyway)
  model: distributional # whose δ-drops filter BC's data: distributional (the paper's) | scalar (TD3+BC critic) | regression (t/T); all three are scored and reported
  window: null          # steps over which a drop is measured (null: chunk_len, the paper's chunk)

train_policy:
  variants: [all, filtered, oracle_filtered, filtered_mirror]  # offline rows (any subset, in this order); oracle_filtered: ground-truth failed attempts removed
  seeds: [0]            # training seeds per variant (each trained and evaluated; outputs per seed, resumable per (variant, seed))
  steps: 8000           # gradient steps of flow-matching BC per variant (in-RAM batches: ~5 ms a step on one idle core)
  batch_size: 256       # chunks per batch
  lr: 0.001             # Adam learning rate
  lr_schedule: cosine   # constant | cosine (decay to 0 over `steps`)
  ema_decay: 0.999      # moving average of the weights, saved as the policy (0: the last iterate)
  mirror_p: 0.5         # probability that a sample is mirrored (filtered_mirror)
  cut_chunks: false     # filtered variants: a kept step's chunk target ends before the next removed step (padded, no loss) instead of running on through it
  checkpoint_every: 500 # steps between checkpoints
  workers: 2            # (variant, seed) trainings run at a time, in their own processes (one torch thread each)

executor:
  kind: receding        # evaluate's executor: receding (execute_steps, then re-plan) | temporal_ensemble (ACT); warmup and steer always recede
  execute_steps: 10     # receding horizon: actions executed per predicted chunk (<= chunk_len)
  ensemble_decay: 0.01  # temporal_ensemble: ACT's m (> 0 favours older chunks)
  jerk_weight: 0.0      # trajectory optimiser jerk weight (0 disables the optimiser)

evaluate:
  episodes: 20          # evaluation episodes (fixed layouts) per policy and seed: the same layouts for every row
  workers: 2            # ParallelEnv workers
  seed: 1000            # seed of the evaluation layouts (fixed across policies and stages)
  noise: [zero]         # evaluation passes, in order: zero (ε = 0, the prior's mode; where steering starts; the headline) and/or sample (ε ~ N(0, I))
  time_limit_min: null  # stop (resumably, no done.json) after the evaluation that passes this many minutes; null: no limit. For running the study in parts

warmup:
  episodes: 16          # rollouts into the off-policy buffer (split evenly over the sources)
  source: offline       # whose: start (the steered policy, steer.start_from) | offline (every offline-trained variant and seed, the start first; the paper's "offline-trained checkpoints")
  realign_updates: 200  # critic re-alignment updates (backbone frozen, predictor untouched)
  realign_target: td    # what re-alignment fits the action critic to: td (its temporal-difference target) | return (each warm-up rollout's own discounted return, Monte-Carlo, as train_progress's warm start)
  workers: 2            # collector env workers
  sigma: 0.5            # exploration std in noise space of these rollouts (1: the offline policy's own N(0, I)); why: docs/calibration-2026-12.md
  heldout_every: 4      # every k-th warm-up episode is held out of re-alignment to check it (0: no check; 1, all held out, is refused)
  heldout_batches: 8    # fixed batches of held-out slices the check's loss is averaged over

steer:
  start_from: filtered_mirror  # the offline policy steered (and warmed up): a train_policy variant, or best (by evaluation)
  start_seed: 0         # which training seed of that variant (runs with several seeds per variant)
  trust_region: norm    # noise-space trust region of the steering loss: norm (½‖ε‖² <= d s²/2) | box (|ε_i| <= s)
  trust_scale: 0.5      # s: the exploration scale whose rollouts succeed (warmup.sigma)
  rounds: 6             # update rounds (each after `episodes_per_round` new episodes)
  episodes_per_round: 4 # new episodes between update rounds (the paper: 12)
  updates_per_round: 50 # updates per round (the paper: 50)
  batch_slices: 16      # slices per update batch (half off-, half on-policy)
  slice_len: 20         # steps per slice (each step a chunk start; 2H gives most starts a full chunk)
  steps_per_batch: 50   # collector steps per env between replay extensions
  lr: 0.0003            # Adam learning rate of the three steering optimisers
  tau: 0.005            # target soft-update rate
  sigma_init: 0.5       # initial exploration std in noise space (the warm-up's)
  sigma_end: 0.25       # final exploration std
  penalty_coef: 1.0     # weight of the noise-norm penalty of the steering loss
  workers: 2            # collector env workers
  on_policy_capacity: 20000   # transitions kept on-policy (two most recent policy versions)
  off_policy_capacity: 100000 # transitions in the off-policy ring
  eval_every: 0         # rounds between periodic evaluations (0: only the final one)
  eval_episodes: 4      # episodes of each periodic evaluation

# Hydra's own settings, read only by `--multirun` (and Hydra's other flags); a plain run composes without them.
hydra:
  job:
    chdir: false        # jobs run in the launching folder: run.root and run.upstream mean the same paths
  sweep:
    dir: ${run.root}/sweeps/${run.name}  # a sweep's folder: job k's run directory is <dir>/<k> (the same command resumes it)
    subdir: ${hydra.job.num}
  run:
    dir: ${run.root}/${run.name}  # `--run`: Hydra's .hydra/ record goes into the run directory
