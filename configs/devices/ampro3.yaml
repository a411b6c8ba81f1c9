# AMPRO3 transfemoral powered prosthesis (Zhao et al. 2017; Gehlhar et al. RA-L 2022).
# Published: 5.95 kg prosthesis alone (10.54 kg with iWalk adapter, electronics, battery),
# knee 120:1 and ankle 175:1 harmonic drives, MOOG BN23 motors with 1 N m peak torque.
# Link lengths, mass split, COMs, inertias, rotor inertia and friction are estimates
# from the published totals and typical BN23 / harmonic-drive data: [verify] against CAD.
name: ampro3
description: AMPRO3 knee-ankle prosthesis, equivalent subsystem below the socket load cell
links:
  socket:            # load cell and knee housing: socket interface -> knee axis
    length_m: 0.07
    mass_kg: 1.2
    com_m: [0.0, -0.035]
    inertia_kgm2: 0.0030
  shank:             # knee axis -> ankle axis; knee motor, drives and pylon
    length_m: 0.40
    mass_kg: 3.4
    com_m: [0.0, -0.14]
    inertia_kgm2: 0.045
  foot:              # ankle axis -> sole; ankle drive output, foot plate and shoe
    length_m: 0.08
    mass_kg: 1.1
    com_m: [0.045, -0.045]
    inertia_kgm2: 0.0060
joints:
  knee:
    gear_ratio: 120.0
    motor_peak_torque_nm: 1.0
    efficiency: 0.8                   # [verify]
    rotor_inertia_kgm2: 1.2e-5        # BN23 rotor [verify]; reflected 0.17 kg m^2
    coulomb_friction_nm: 1.0          # [verify]
    viscous_friction_nm_s_rad: 0.3    # [verify]
    position_min_rad: -0.05           # hyperextension stop
    position_max_rad: 1.9
    velocity_max_rad_s: 7.0
    rated_torque_mnm: 330.0           # Elmo 0x6076 [verify]
    encoder_counts_per_rev: 8000
  ankle:
    gear_ratio: 175.0
    motor_peak_torque_nm: 1.0
    efficiency: 0.8
    rotor_inertia_kgm2: 1.2e-5
    coulomb_friction_nm: 1.5
    viscous_friction_nm_s_rad: 0.4
    position_min_rad: -0.45
    position_max_rad: 0.35
    velocity_max_rad_s: 5.0
    rated_torque_mnm: 330.0
    encoder_counts_per_rev: 8000
foot:
  ankle_height_m: 0.08
  heel_x_m: -0.06
  toe_x_m: 0.19
  insole:
    cell_pitch_m: 0.0128
    length_m: 0.26
    heel_width_m: 0.064
    arch_width_m: 0.055
    ball_width_m: 0.096
    heel_x_m: -0.06
    full_scale_kpa: 206.8
    expected_cells: 101
load_cell:
  link: socket
  x_m: 0.0
  z_m: 0.0
  pitch_rad: 0.0
imu:
  link: socket
  x_m: 0.03
  z_m: -0.02
  pitch_rad: 0.0
