# A blinded, randomised comparison of three knee controllers (codes A, B, C).
# Each round runs every controller once, in a random order (balanced: every controller
# appears once per round); the code <-> controller allocation is drawn from `seed` and
# sealed in the study directory's allocation.json until `prosthesis study unblind`.
name: blinded_abc
description: Force-sensing ID-CLF-QP vs no-sensor ID-CLF-QP vs trajectory PD, subject blinded
base: sim_rubber_floor          # run config (configs/<name>.yaml or a path)
subject: S01                    # the trial database's subject id
slot: knee
controllers:
  - {type: id_clf_qp}
  - {type: id_clf_qp_no_sensor}
  - {type: pd}
rounds: 2                       # blocks = rounds x controllers
trials_per_block: 1
trial_duration_s: 8.0           # per trial; warm-up is the first two step cycles
seed: 20261216
ratings:
  - {name: comfort, prompt: "How comfortable did the knee feel?", min: 1, max: 10}
  - {name: confidence, prompt: "How confident were you in the knee?", min: 1, max: 10}
# `prosthesis study run` only: the simulated subject's rating model, fixed before any run:
# rating = max - (max - min) * mean_knee_rmse / rmse_worst_rad + N(0, noise_sd), rounded and
# clipped to [min, max]; a block with a fall rates min.
simulated_subject:
  rating_seed: 7
  noise_sd: 1.0
  rmse_worst_rad: 0.3
