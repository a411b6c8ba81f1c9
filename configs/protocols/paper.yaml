# The paper's experiment (Gehlhar, Yang, Ames, RA-L 2022, section V) in simulation.
# Table A ("terrains"): force-sensing vs no-sensor ID-CLF-QP on four terrains, subject 1.
# Table B ("controllers"): four knee controllers, two subjects, rubber floor.
# Every trial walks at least `trial.steps` prosthesis steps and is scored over 11 step
# cycles after a warm-up, as in the paper. This file is data: add terrains, subjects,
# controllers, speeds (speeds_m_s) or gain sweeps (gain_grid) to a table.
name: paper
description: >-
  Knee tracking RMSE (rad) of the force-sensing ID-CLF-QP and its comparison controllers
  in the simulated world (perturbed plant, compliant per-cell contact, simulated human).
base:
  device: ampro3
  hal: {mode: sim}
  gait: normative
  controllers:
    ankle: {type: ankle_setpoint_pd}   # the paper's varying set-point PD on the ankle
  sim:
    model_perturbation: 0.03
    # The load cell is polled over CAN once per loop: its sample reaches the controller one
    # period later (the emulated HAL measures about one period, docs/decisions/hal.md).
    # Insole (200 Hz UDP scans, 5 ms, paper) and IMU (750 Hz) keep their defaults.
    sensors: {load_cell: {delay_s: 0.006}}
seeds: [0, 1, 2, 3, 4]   # five seeds (issue 12 item 8)
trial:
  steps: 30            # prosthesis steps walked per trial (>= 30, as in the paper)
  steps_per_cycle: 1   # one prosthesis step per step cycle
  warmup_cycles: 2
  scored_cycles: 11
# nu_pd gains and every user-selected QP term, shared by all ID-CLF-QP variants
# ("kept consistent between controllers", paper section V). The paper reports no gains:
# epsilon is a protocol decision. `epsilon` here is only the fallback when no sweep runs;
# with `epsilon_sweep` below the headline epsilon is set by its criterion. The matched PD
# (`pd`, gain_source: epsilon) takes the same epsilon: its gains are the CARE Kp, Kd times
# the device's effective knee inertia per domain (plugins/trajectory_pd.py).
shared_gains:
  epsilon: 0.1
  q_diag: [1.0, 1.0]
  rho: 1.0
  sigma: 1.0e-9         # the controller default (docs/decisions/control.md)
  w_output: 1.0
  w_contact: 100.0
controllers:
  id_clf_qp: {type: id_clf_qp}
  id_clf_qp_no_sensor: {type: id_clf_qp_no_sensor}
  id_clf_qp_force_estimate: {type: id_clf_qp_force_estimate, params: {force_window: 30}}
  pd: {type: pd, params: {gain_source: epsilon}}   # matched output dynamics
  pd_tuned: {type: pd}   # the explicitly tuned PD (150 / 5 stance, 60 / 2 swing): its own row
# Epsilon sweep, run before the tables. CRITERION (written before the run, issue 12 item 1):
# the headline epsilon is the stiffest (smallest) swept value at which every trial of every
# swept controller completes its scored cycles without a fall and commands the knee torque
# at its limit (>= 99 % of the drive's peak) in at most 1 % of its scored stance ticks. If
# no value qualifies, the softest is used and tables.md says so. Tracking RMSE plays no part.
epsilon_sweep:
  values: [0.1, 0.05, 0.034, 0.025]
  terrain: rubber_floor
  subject: subject1
  controllers: [id_clf_qp, id_clf_qp_no_sensor, id_clf_qp_force_estimate, pd]
  max_stance_saturation: 0.01
  require_complete: true
tables:
  - name: terrains
    title: "Table A: tracking RMSE of 4 terrains for 2 controllers (subject 1)"
    terrains: [rubber_floor, track, grass, sidewalk]
    subjects: [subject1]
    controllers: [id_clf_qp, id_clf_qp_no_sensor]
    rows: terrain
    columns: controller
  - name: controllers
    title: "Table B: tracking RMSE of 4 controllers for 2 subjects (rubber floor)"
    terrains: [rubber_floor]
    subjects: [subject1, subject2]
    controllers: [id_clf_qp, id_clf_qp_no_sensor, id_clf_qp_force_estimate, pd, pd_tuned]
    rows: controller
    columns: subject
labels:
  rubber_floor: Rubber Fl.
  track: Track
  grass: Grass
  sidewalk: Sidewalk
  id_clf_qp: Sensor
  id_clf_qp_no_sensor: No Sensor
  id_clf_qp_force_estimate: Force Est
  pd: PD Control
  pd_tuned: PD (tuned 150/5)
  subject1: Subject 1
  subject2: Subject 2
