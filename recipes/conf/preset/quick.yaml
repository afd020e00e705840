# @package _global_
# quick (default): config.yaml's values -- state observations, MLP chunk models, sizes that finish on a
# 2-core CPU in about 20 minutes (docs/calibration-2026-12.md) -- with one exception:
preset_name: quick      # names the run directory (runs/quick)
filter:
  # quick's 1500-update critic misses the held-out progress check narrowly (docs/calibration-2026-12.md):
  # it filters anyway, and its report shows the check as failed; preset=study requires the check
  require_progress_check: false
