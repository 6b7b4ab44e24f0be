"""`tasa-eval reproduce`: the paper's whole evaluation protocol on the simulated rig, as one resumable command.

plan (sizes: full / demo / quick), markers (completion markers), commands (tasa-sim / tasa-train in-process),
one module per kind of step (generate, train, selftouch, rollouts, success, separation), steps (the ordered
protocol), runner (progress, timing, resuming), report (report.md) and cli (the subcommand's config).
Nothing heavy is imported here.
"""
