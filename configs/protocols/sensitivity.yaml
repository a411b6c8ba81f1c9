# Robustness of the finding (issue 12 item 8): the terrain table (Table A of paper.yaml) with
# the simulator's uncertain numbers moved one at a time. Contact stiffness, damping and
# friction are the terrain files' [verify] values (REFERENCE_DATA section 3 gives ranges of
# about x0.5 ... x2), so x0.5 and x1.5; subject mass +-15 % (the spread of the paper's two
# subjects and of adult body mass); sensor noise x2 (every white-noise and bias number of
# the sensor models doubled). Every cell carries a `variant` key; the nominal cells have none.
# Epsilon is fixed at the headline value that paper.yaml's criterion chose in the run of
# docs/results (no sweep here). Three seeds keep the 240 trials within the 30-minute budget
# on this 2-core machine; the paper protocol has five.
name: sensitivity
description: >-
  Knee tracking RMSE (rad) of the force-sensing and no-sensor ID-CLF-QP on four terrains
  (subject 1) with contact, subject and sensor parameters varied one at a time.
base:
  device: ampro3
  hal: {mode: sim}
  gait: normative
  controllers:
    ankle: {type: ankle_setpoint_pd}
  sim:
    model_perturbation: 0.03
    sensors: {load_cell: {delay_s: 0.006}}   # one CAN poll, as paper.yaml
seeds: [0, 1, 2]
trial:
  steps: 30
  steps_per_cycle: 1
  warmup_cycles: 2
  scored_cycles: 11
shared_gains:
  epsilon: 0.025        # headline epsilon of paper.yaml's run (docs/results/sweep.json)
  q_diag: [1.0, 1.0]
  rho: 1.0
  sigma: 1.0e-9
  w_output: 1.0
  w_contact: 100.0
controllers:
  id_clf_qp: {type: id_clf_qp}
  id_clf_qp_no_sensor: {type: id_clf_qp_no_sensor}
variants:
  stiffness_x0.5: {terrain_scale: {stiffness: 0.5}}
  stiffness_x1.5: {terrain_scale: {stiffness: 1.5}}
  damping_x0.5: {terrain_scale: {damping_s_m: 0.5}}
  damping_x1.5: {terrain_scale: {damping_s_m: 1.5}}
  friction_x0.5: {terrain_scale: {friction: 0.5}}
  friction_x1.5: {terrain_scale: {friction: 1.5}}
  mass_-15pct: {subject_scale: {mass_kg: 0.85}}
  mass_+15pct: {subject_scale: {mass_kg: 1.15}}
  noise_x2:
    set:   # twice the defaults of framework/config/sim.py
      sim.sensors.encoder.torque_noise_nm: 0.1
      sim.sensors.load_cell.noise_fs: 0.001
      sim.sensors.load_cell.drift_fs_per_min: 0.002
      sim.sensors.insole.noise_fs: 0.01
      sim.sensors.insole.gain_sd: 0.1
      sim.sensors.insole.step_gain_sd: 0.02
      sim.sensors.imu.gyro_noise_deg_s_rthz: 0.04
      sim.sensors.imu.gyro_bias_instability_deg_h: 30.0
      sim.sensors.imu.accel_noise_ug_rthz: 300.0
      sim.sensors.imu.accel_bias_mg: 40.0
      sim.sensors.imu.orientation_noise_deg: 0.2
tables:
  - name: terrains
    title: "Table A: tracking RMSE of 4 terrains for 2 controllers (subject 1)"
    terrains: [rubber_floor, track, grass, sidewalk]
    subjects: [subject1]
    controllers: [id_clf_qp, id_clf_qp_no_sensor]
    rows: terrain
    columns: controller
labels:
  rubber_floor: Rubber Fl.
  track: Track
  grass: Grass
  sidewalk: Sidewalk
  id_clf_qp: Sensor
  id_clf_qp_no_sensor: No Sensor
  subject1: Subject 1
