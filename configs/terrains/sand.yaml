# Dry sand (Bekker): k 1.5e6 at n = 1.1, loading only, unloading 10-50x stiffer;
# shear (c + p tan 28 deg)(1 - exp(-j/K)), K 1-2.5 cm [verify]: mu = tan 28 deg and a
# bristle as soft as the Janosi-Hanamoto initial slope (ratio about 1).
name: sand
description: dry loose sand
stiffness: 1.5e6
exponent: 1.1
damping_s_m: 0.0
friction: 0.53
bristle_ratio: 1.0
roughness_rms_m: 0.005
roughness_wavelength_m: [0.1, 0.5]
unloading_ratio: 20.0
sources: REFERENCE_DATA.md section 3 (Bekker, Janosi-Hanamoto) [verify]
