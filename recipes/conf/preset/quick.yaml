# @package _global_
# quick (default): config.yaml's values as they are -- state observations, MLP chunk models,
# sizes that finish on a 2-core CPU in about 18 minutes (docs/calibration-2026-12.md). Nothing to override.
preset_name: quick      # names the run directory (runs/quick)
