# Grass / turf (paper terrain 3): about 2e8 at n = 1.5 (about 8 mm at 150 kPa),
# plastic set (unloading stiffer than loading: ratio [verify]), uneven 3-8 mm
# over 0.1-0.3 m.
name: grass
description: natural grass on soil
stiffness: 2.0e8          # N/m^3.5
exponent: 1.5
damping_s_m: 2.0
friction: 0.55
roughness_rms_m: 0.005
roughness_wavelength_m: [0.1, 0.3]
unloading_ratio: 4.0      # [verify]
sources: REFERENCE_DATA.md section 3
