# @package _global_
# full: camera observations, the GR-RL transformer, paper-like amounts of data and training.
# Meant for a GPU: python -m recipes.shoelace.pipeline preset=full device=cuda
defaults:
  - override /env: pixels
  - override /model: grrl

preset_name: full       # names the run directory (runs/full)
torch_threads: 4        # more intra-op threads for the bigger model
chunk_len: 16           # longer chunks, as in the paper
task:
  difficulty: 0.5       # wider randomisation
collect_demos:
  num_demos: 400        # teleoperated episodes
  workers: 8            # simulator processes
  checkpoint_every: 16  # episodes per atomic append
train_progress:
  steps: 50000          # critic gradient steps
  batch_slices: 32      # slices per batch
  checkpoint_every: 2000
train_policy:
  steps: 100000         # flow-BC steps per variant
  batch_size: 128       # chunks per batch (images make batches heavy)
  lr: 0.0003            # Adam learning rate
  checkpoint_every: 2000
evaluate:
  episodes: 100         # evaluation episodes per policy
  workers: 8            # ParallelEnv workers
warmup:
  episodes: 48          # offline-policy rollouts
  realign_updates: 2000 # critic re-alignment updates
  workers: 8
steer:
  rounds: 60            # update rounds
  episodes_per_round: 12  # the paper's cadence: 12 episodes ...
  updates_per_round: 50   # ... then 50 updates
  batch_slices: 32
  workers: 8
  eval_every: 10        # rounds between periodic evaluations
  eval_episodes: 24     # episodes per periodic evaluation
