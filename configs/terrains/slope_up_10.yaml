# Rubber floor tilted 10 deg along the walking direction (uphill).
name: slope_up_10
description: 10 deg uphill ramp, rubber surface
stiffness: 7.0e8
exponent: 1.0
damping_s_m: 0.7
friction: 0.9
roughness_rms_m: 0.0003
roughness_wavelength_m: [0.02, 0.3]
slope_deg: 10.0
sources: REFERENCE_DATA.md section 3
