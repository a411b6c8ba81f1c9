# Concrete sidewalk (paper terrain 4): >= 1e10 N/m^3, the shoe dominates;
# roughness 1-2 mm (expansion joints are not modelled).
name: sidewalk
description: dry concrete sidewalk
stiffness: 1.0e10
exponent: 1.0
damping_s_m: 0.5
friction: 0.9
roughness_rms_m: 0.0015
roughness_wavelength_m: [0.05, 1.0]
sources: REFERENCE_DATA.md section 3
