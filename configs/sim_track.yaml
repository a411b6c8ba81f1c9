# Simulated trial on the paper's track (Gehlhar et al. RA-L 2022, section VI):
# force-sensing ID-CLF-QP on the knee (fallback: trajectory PD), varying set-point
# PD on the ankle, subject 1, normative gait. The controller rate is the paper's
# 166 Hz (BeagleBone loop); the plant runs at 2 kHz underneath.
device: ampro3
subject: subject1
gait: normative
hal:
  mode: sim
controllers:
  knee:
    type: id_clf_qp
    fallback: {type: pd}
    # Swap at run time, or start with one: --set controllers.knee.type=id_clf_qp_no_sensor
    # (an alternative named as the type is promoted, not configured twice). All three QP
    # variants run with identical (default) gains and QP terms, as in the paper.
    alternatives:
      - {type: id_clf_qp_no_sensor}
      - {type: id_clf_qp_force_estimate}
      - {type: pd}
  ankle:
    type: ankle_setpoint_pd
    fallback: {type: ankle_setpoint_pd}
scheduler:
  rate_hz: 166
sim:
  terrain: track
  seed: 1
  plant_rate_hz: 2000
  model_perturbation: 0.03
  human: {type: scripted}
telemetry:
  name: sim_track
