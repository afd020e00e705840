# @package _global_
# The shoe-lacing task on ByteMini-v2: the task's knobs (bytemini.TaskConfig) and the scripted
# teleoperator's noise (bytemini.teleop.TeleopNoise). The robot's own facts (action layout, pose
# pairs, cameras, stage names, mirror map) are bytemini's and are read from it, never spelled here.
# How these values were chosen: docs/calibration-2026-12.md.
task:
  difficulty: 0.0       # [0, 1]: shoe-pose / lace-layout randomisation (0: repeatable layouts)
  target_eyelets: [2]   # eyelets an instruction may name (1..4)
  target_ends: [left, right]    # lace ends an instruction may name
  max_steps: 500        # policy steps (25 Hz) before an episode is truncated
  eyelet_radius: 0.011  # ring centre-line radius (m): the clearance knob (lace radius 3 mm, ring rod 1.5 mm)
  eyelet_pitch: 0.03    # distance between neighbouring eyelets (m), before the shoe-size scale
  grasp_capture: 0.015  # closed jaws take a lace segment within this distance (m) of the pinch point (0: only one they close onto)

teleop:
  hesitation_prob: 0.05 # chance per motion segment of a pause
  hesitation_steps: [4, 14]  # pause length range (policy steps)
  speed_range: [0.85, 1.15]  # per-segment speed multiplier range
  jitter: 0.0008        # hand-tremor std (m)
  miss_prob: 0.25       # chance an insertion attempt is aimed off (then retried): the retries the filter must find
  miss_offset: 0.012    # aiming error of a missed attempt (m)
  drop_prob: 0.02       # chance of dropping the end during transport (then re-grasped)
  fail_prob: 0.02       # chance of an unrecoverable fumble per episode
  dart_std: 0.003       # std (m) of a slow offset on the executed pinch targets, not recorded (DART): demos that show corrections
  dart_corr: 0.95       # its per-step AR(1) correlation
  lineup_error: 0.0     # std (m) of the operator's coarse first line-up outside the eyelet (recorded; its closed-loop corrections cancel it)
  lineup_servo: false   # at the eyelet the operator servos on the observed tip every step (true) instead of waiting 5 steps to look before each of 3 corrections
  servo_gain: 0.15      # fraction of the tip's sideways offset the servoing command moves per step
  servo_tol: 0.0015     # offset (m) under which the servoed line-up is done
  miss_first_attempt: false  # a systematic misjudgement: every episode's first insertion is aimed straight above the ring (a mistake BC copies)
