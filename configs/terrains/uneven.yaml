# Uneven outdoor ground: track-like stiffness, 10 mm RMS undulation over 0.2-1.5 m.
name: uneven
description: uneven packed ground
stiffness: 2.5e8
exponent: 1.0
damping_s_m: 1.0
friction: 0.7
roughness_rms_m: 0.01
roughness_wavelength_m: [0.2, 1.5]
sources: REFERENCE_DATA.md section 3 (roughness chosen, not measured)
