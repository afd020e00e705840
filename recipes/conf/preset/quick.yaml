# @package _global_
# quick (default): config.yaml's values -- state observations, MLP chunk models, sizes that finish on a
# 2-core CPU in about 20 minutes (docs/calibration-2026-12.md) -- with two exceptions:
preset_name: quick      # names the run directory (runs/quick)
task:                   # as preset=study: jittered layouts, so that evaluation layouts differ (at difficulty 0 they
  difficulty: 0.2       # are a handful of starts, size x end, docs/calibration-2026-12.md)
filter:
  # quick's 1500-update critic misses the held-out progress check narrowly (docs/calibration-2026-12.md):
  # it filters anyway, and its report shows the check as failed (as preset=study; the default refuses)
  require_progress_check: false
