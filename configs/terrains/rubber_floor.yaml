# Indoor rubber floor (paper terrain 1). Stiffness [verify]; the shoe dominates.
# Sources: shared REFERENCE_DATA.md section 3 (sports-floor and elastomer data).
name: rubber_floor
description: indoor rubber floor, stiff and grippy
stiffness: 7.0e8          # N/m^3 (n = 1), range 5e8-1e9 [verify]
exponent: 1.0
damping_s_m: 0.7
friction: 0.9
roughness_rms_m: 0.0003
roughness_wavelength_m: [0.02, 0.3]
sources: REFERENCE_DATA.md section 3
