# Paper subject 2 (non-amputee with iWalk adapter): 1.80 m, 75 kg.
name: subject2
height_m: 1.80
mass_kg: 75.0
walking_speed_m_s: 0.78
cadence_steps_min: 82.0
stride_time_cv: 0.02
thigh_angle_sd_deg: 1.5
