# The paper's future work (issue 15 item 4) in the simulated world, with paper.yaml's base,
# trial length and shared gains (epsilon 0.025: paper.yaml's headline epsilon by its sweep
# criterion, docs/results/tables.md; fixed here, no sweep - these rows are not a tuning run).
# Table A ("gaits"): the force-sensing knee ID-CLF-QP (ankle: set-point PD) walking the
#   normative gait vs the HZD-optimised gait of subject 1 (configs/gaits/optimized_subject1.yaml,
#   docs/decisions/gaitopt.md), four terrains, subject 1.
# Table B ("knee_ankle"): the knee QP + ankle set-point PD pair vs the knee-and-ankle
#   ID-CLF-QP claiming both joints (docs/decisions/knee-ankle.md), four terrains, subject 1.
#   The two-joint row is laid out as configs/sim_knee_ankle_*.yaml: it takes the ankle slot
#   (runs first) with the ankle PD as its fallback; the knee slot stands by with the knee QP
#   (fallback: PD) and steps in, same tick, if the two-joint QP fails.
# Table C ("biped"): "biped human, rubber floor": the optimised-gait row with the scripted human
#   vs the bipedal human (sim.human.type: biped, docs/decisions/biped.md), rubber floor only.
name: future_work
description: >-
  Knee tracking RMSE (rad) of the paper's future-work controllers in the simulated world
  (perturbed plant, compliant per-cell contact, simulated human): an optimised gait for the
  force-sensing knee ID-CLF-QP, and one ID-CLF-QP on both knee and ankle with heel-strike /
  flat-foot / toe-roll contact domains.
base:
  device: ampro3
  hal: {mode: sim}
  gait: normative
  controllers:
    ankle: {type: ankle_setpoint_pd}   # the paper's varying set-point PD on the ankle
  sim:
    model_perturbation: 0.03
    sensors: {load_cell: {delay_s: 0.006}}   # as paper.yaml (one CAN poll period)
seeds: [0, 1, 2]
trial:
  steps: 30
  steps_per_cycle: 1
  warmup_cycles: 2
  scored_cycles: 11
shared_gains:   # paper.yaml's, with its headline epsilon
  epsilon: 0.025
  q_diag: [1.0, 1.0]
  rho: 1.0
  sigma: 1.0e-9
  w_output: 1.0
  w_contact: 100.0
controllers:
  id_clf_qp: {type: id_clf_qp}   # normative gait (the base's)
  # The optimised gait is flat-footed (its stance ankle rises from the strike), so the default
  # ankle law, which holds the angle at the onset of controlled dorsiflexion after a loading
  # response, does not apply (plugins/ankle_setpoint_pd.py refuses it): these rows run the
  # previous ankle (bandwidth law on the gait's angle, the swing curve, no ground bound).
  id_clf_qp_optimized:
    type: id_clf_qp
    gait: optimized_subject1
    ankle: &previous_ankle
      type: ankle_setpoint_pd
      params: {stance_law: bandwidth, swing_setpoint: gait, ground_bound: false}
  # the multi-contact optimum (heel rocker, flat foot, toe roll, double supports;
  # docs/decisions/gaitopt.md "Multi-contact gait"): its stance ankle has a loading response,
  # so it runs the default ankle law
  id_clf_qp_multicontact:
    type: id_clf_qp
    gait: optimized_subject1_multicontact
  # the optimised-gait row with the bipedal human (hal/sim/biped_human.py) instead of the
  # scripted one: the socket wrench from the human body's dynamics (docs/decisions/biped.md)
  id_clf_qp_biped:
    type: id_clf_qp
    gait: optimized_subject1_second_pass   # the trajectory the biped's controller was chosen on
    ankle: *previous_ankle
    human: {type: biped, params: {gait_report: optimized_subject1_second_pass}}
  knee_ankle_id_clf_qp:
    type: knee_ankle_id_clf_qp
    claims: both
    fallback: {type: ankle_setpoint_pd}
    knee: {type: id_clf_qp, fallback: {type: pd}}
tables:
  - name: gaits
    title: "Table A: force-sensing knee ID-CLF-QP, normative vs optimised gaits (two-domain, multi-contact; subject 1)"
    terrains: [rubber_floor, track, grass, sidewalk]
    subjects: [subject1]
    controllers: [id_clf_qp, id_clf_qp_optimized, id_clf_qp_multicontact]
    rows: terrain
    columns: controller
  - name: knee_ankle
    title: "Table B: knee QP + ankle PD vs knee-and-ankle ID-CLF-QP (subject 1)"
    terrains: [rubber_floor, track, grass, sidewalk]
    subjects: [subject1]
    controllers: [id_clf_qp, knee_ankle_id_clf_qp]
    rows: terrain
    columns: controller
  - name: biped
    title: "Table C: biped human, rubber floor (force-sensing knee ID-CLF-QP, optimised gait, subject 1)"
    terrains: [rubber_floor]
    subjects: [subject1]
    controllers: [id_clf_qp_optimized, id_clf_qp_biped]
    rows: terrain
    columns: controller
labels:
  rubber_floor: Rubber Fl.
  track: Track
  grass: Grass
  sidewalk: Sidewalk
  id_clf_qp: Knee QP + ankle PD (normative gait)
  id_clf_qp_optimized: Knee QP + ankle PD (optimised gait)
  id_clf_qp_multicontact: Knee QP + ankle PD (multi-contact optimised gait)
  knee_ankle_id_clf_qp: Knee-ankle QP
  id_clf_qp_biped: Knee QP + ankle PD (optimised gait, biped human)
  subject1: Subject 1
