# The library's MLP chunk models (torchrl_grrl.modules.mlp_chunk) on state + privileged.
kind: mlp               # model family: mlp | grrl
hidden: [256, 256]      # hidden sizes of every MLP (flow velocity, critics, actor, noise nets)
flow_steps: 10          # Euler steps of the flow policy
noise_bound: 3.0        # tanh bound of the predicted noise (null: unbounded)
actor_scale: 3.0        # TD3+BC actor range in normalised action units (±std multiples)
relative_actions: true  # predict wrist-pose targets relative to the measured pinch pose (bytemini.ACTION_STATE_PAIRS); false: absolute
