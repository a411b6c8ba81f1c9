# Paper subject 1 (non-amputee with iWalk adapter): 1.70 m, 62 kg.
# Prosthesis walking speed and cadence from the walk ratio (REFERENCE_DATA.md section 1).
name: subject1
height_m: 1.70
mass_kg: 62.0
walking_speed_m_s: 0.75
cadence_steps_min: 84.0
stride_time_cv: 0.02
thigh_angle_sd_deg: 1.5
