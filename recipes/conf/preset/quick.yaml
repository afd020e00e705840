# @package _global_
# quick (default): config.yaml's values as they are -- state observations, MLP chunk models,
# sizes that finish on a 2-core CPU in about 28 minutes (300 demos; 150 took 19.5). Nothing to override.
preset_name: quick      # names the run directory (runs/quick)
