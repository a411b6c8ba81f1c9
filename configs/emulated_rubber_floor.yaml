# Emulated trial on the rubber floor: the REAL drivers over REAL transports in
# real time - Elmo drives over CANopen and the SRI load cell over CAN (SLCAN to
# an adapter emulator), the Yost IMU's binary protocol over a serial link (both
# over TCP on 127.0.0.1), insole frames over UDP on 127.0.0.1 - talking to
# device emulators driven by the simulated world in a child process (hal/build.py). Same controllers as
# configs/sim_rubber_floor.yaml. Per-device overrides: hal.devices.<name>.params
# (knee, ankle, load_cell, imu, insole) are merged over the emulated defaults.
device: ampro3
subject: subject1
gait: normative
hal:
  mode: emulated
controllers:
  knee:
    type: id_clf_qp
    fallback: {type: pd}
    alternatives:
      - {type: id_clf_qp_no_sensor}
      - {type: id_clf_qp_force_estimate}
      - {type: pd}
  ankle:
    type: ankle_setpoint_pd
    fallback: {type: ankle_setpoint_pd}
scheduler:
  rate_hz: 166
  # SCHED_FIFO for the loop and (same priority) the emulator process: on a shared
  # machine the world, the emulators and the loop otherwise wait behind other jobs
  # (measured at load 7 on 2 cores: lateness p99 21-37 ms without, < 0.5 ms with).
  rt: {priority: 50}
sim:
  terrain: rubber_floor
  seed: 1
  plant_rate_hz: 2000
  model_perturbation: 0.03
  human: {type: scripted}
telemetry:
  name: emulated_rubber_floor
