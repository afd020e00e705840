# The library's MLPChunkModel (torchrl_grrl.modules.mlp_model) on state + privileged.
kind: mlp               # model family: mlp | grrl
hidden: [256, 256]      # hidden sizes of every MLP (flow velocity, critics, actor, noise nets)
flow_steps: 10          # Euler steps of the flow policy
noise_bound: 3.0        # tanh bound of the predicted noise (null: unbounded)
actor_scale: 3.0        # TD3+BC actor range in normalised action units (±std multiples)
relative_actions: measured  # wrist-pose targets relative to: measured (the measured pinch pose) | command (the last command) | none (absolute)
command_features: false  # also read the last command minus the measured pose
egocentric: true        # also read every lace keypoint and eyelet centre minus each pinch position (bytemini.EGOCENTRIC_POINTS)
egocentric_readers: policy  # which networks read them: policy (the flow and the noise predictor; the critics and progress baselines do not) | all
goal_features: true     # also read the instructed tip and eyelet (bytemini.GOAL_POINTS) minus each pinch and each other (read by egocentric_readers): BC threaded 15 -> 42% (docs/calibration-2026-12.md)
critic_init_value: 0.0  # chunk critics start near value 0 (sparse success reward); null: default init
critic_arch: per_head  # chunk critics: per_head (MLPChunkCritic, one MLP pass per head) | masked (MaskedChunkCritic, every head in one masked pass)
