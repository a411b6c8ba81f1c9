# Emulated trial with a fault plan: 5 % of insole frames lost, the IMU stream
# killed for 200 ms at 8 s (plan clock: seconds since the emulators started).
# Everything else as configs/emulated_rubber_floor.yaml. The record shows each
# fault window (fault_start / fault_end events) and the safety layer's response.
device: ampro3
subject: subject1
gait: normative
hal:
  mode: emulated
  faults:
    seed: 7
    faults:
      - {device: insole, kind: loss, probability: 0.05}
      - {device: imu, kind: disconnect, start_s: 8.0, duration_s: 0.2}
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
  name: emulated_faults
