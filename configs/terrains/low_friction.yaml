# Slippery floor: rubber-floor stiffness, mu 0.2 (level walking needs about 0.17-0.25).
name: low_friction
description: wet smooth floor
stiffness: 7.0e8
exponent: 1.0
damping_s_m: 0.7
friction: 0.2
roughness_rms_m: 0.0003
roughness_wavelength_m: [0.02, 0.3]
sources: REFERENCE_DATA.md section 3
