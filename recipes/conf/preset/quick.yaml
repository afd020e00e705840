# @package _global_
# quick (default): config.yaml's values -- state observations, MLP chunk models, sizes that finish on a
# 2-core CPU in about 20 minutes (docs/calibration-2026-12.md) -- with one exception:
preset_name: quick      # names the run directory (runs/quick)
task:                   # as preset=study: jittered layouts, so that evaluation layouts differ (at difficulty 0 they
  difficulty: 0.2       # are a handful of starts, size x end, docs/calibration-2026-12.md)
# (the progress check gates the filter as by default: quick's critic passes it, held-out MAE 0.024 <= 0.05,
# docs/reports/quick, read given success; the preset waived the check until 2026-12-24: read as the
# distribution's mean, before 2026-12-18, the critic missed it narrowly)
