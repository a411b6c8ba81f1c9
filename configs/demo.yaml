# make demo: a simulated subject trial on the rubber floor with the clinician's dashboard.
# Subject 1 walks with the force-sensing ID-CLF-QP on the knee and the varying set-point PD on
# the ankle, paced in real time (the default when the dashboard is on), recorded under trials/.
# Open http://127.0.0.1:8080/ and sign in with a demo token (demo-operator or demo-viewer:
# demo only - a real deployment sets its own tokens, see docs/dashboard.md). Ctrl-C stops.
device: ampro3
subject: subject1
gait: normative
hal:
  mode: sim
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
sim:
  terrain: rubber_floor
  seed: 1
dashboard:
  enabled: true
  host: 127.0.0.1
  port: 8080
  users:
    - {name: clinician, role: operator, token_sha256: 9437e87fae95c03d3778f2575bb18ce30e647e51d86a8c37963364e1fc4f374e}
    - {name: observer, role: viewer, token_sha256: 2c409f0dcce66d0c980ae534d1ccdc0fc6738d7fc35d803949919f4dfa3f8834}
recording:
  enabled: true
  dir: trials
trial:
  operator: clinician
  site: simulated rubber floor
telemetry:
  name: demo
