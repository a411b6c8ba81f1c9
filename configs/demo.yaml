# make demo: until the simulated world lands, the bench stand with the joint PD.
# Used for loop-timing benchmarks and for developing a controller plugin.
device: ampro3
subject: subject1
hal:
  mode: standin
controllers:
  knee:
    type: joint_pd
    params: {kp_nm_rad: 40.0, kd_nm_s_rad: 2.0, setpoint_rad: 0.5, amplitude_rad: 0.3, frequency_hz: 0.5}
    fallback: {type: joint_pd, params: {kp_nm_rad: 0.0, kd_nm_s_rad: 3.0}}
    alternatives:
      - {type: zero_torque}
  ankle:
    type: joint_pd
    params: {kp_nm_rad: 60.0, kd_nm_s_rad: 2.0, setpoint_rad: 0.0}
scheduler:
  rate_hz: 1000
  realtime: true
telemetry:
  name: demo
