# Polyurethane outdoor track (paper terrain 2): about 2e8 N/m^3 (1.7-3.8e8).
name: track
description: polyurethane running track
stiffness: 2.5e8
exponent: 1.0
damping_s_m: 0.7
friction: 0.75
roughness_rms_m: 0.001
roughness_wavelength_m: [0.02, 0.5]
sources: REFERENCE_DATA.md section 3
