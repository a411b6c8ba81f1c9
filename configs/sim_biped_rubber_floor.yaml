# The bipedal human on the rubber floor (issue 15 item 3): the human side of the paper's
# amputee-prosthesis biped simulated as a body (hal/sim/biped_human.py), walking the
# HZD-optimised gait of subject 1 under its own controller (SIMBICON-style PDs on the gait's
# pose, the weight transferred before toe-off through the loading response, pre-swing gains, the
# gait's push-off, hip extension against a flexed prosthesis knee; biped3's and biped4's
# comparisons), so the socket wrench comes
# from its dynamics. The prosthesis side is configs/sim_rubber_floor.yaml's:
# force-sensing knee ID-CLF-QP (fallback: trajectory PD), set-point PD on the ankle, both on
# the same optimised gait. Result and parameters: docs/decisions/biped.md.
device: ampro3
subject: subject1
# The second-pass optimum: the trajectory the biped's controller was chosen on (biped.md); on
# the third-pass gait (motor inertia, soft range) it falls at 1.8 s, its re-selection is owed.
gait: optimized_subject1_second_pass
hal:
  mode: sim
controllers:
  knee:
    type: id_clf_qp
    fallback: {type: pd}
  ankle:   # the previous ankle law: the flat-foot optimised gait has no loading response
    type: ankle_setpoint_pd
    params: {stance_law: bandwidth, swing_setpoint: gait, ground_bound: false}
    fallback: {type: ankle_setpoint_pd, params: {stance_law: bandwidth, swing_setpoint: gait, ground_bound: false}}
scheduler:
  rate_hz: 166
duration_s: 40.0
sim:
  terrain: rubber_floor
  seed: 1
  plant_rate_hz: 2000
  model_perturbation: 0.03
  human:
    type: biped
    params: {gait_report: optimized_subject1_second_pass}
telemetry:
  name: sim_biped_rubber_floor
