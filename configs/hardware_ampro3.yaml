# Example for the real prosthesis computer (AMPRO3): the same drivers as the
# emulated mode, on socketcan, a USB serial port and the insole network.
# Check every [verify] against the fitted hardware before the first power-on
# (docs/hardware.md is the bring-up guide). `prosthesis validate` checks it.
device: ampro3
subject: subject1
gait: normative
hal:
  mode: hardware
  devices:
    knee:
      type: elmo_canopen
      params:
        can: {interface: socketcan, channel: can0, bitrate: 1000000}
        node_id: 1
        joint: knee                   # gear, efficiency, rated torque from configs/devices/ampro3.yaml
        controller_node_id: 100       # heartbeat 0x764 from this computer
        controller_heartbeat_ms: 20
        consumer_timeout_ms: 100      # the drive quick-stops 100 ms after the loop stops
        drive_heartbeat_ms: 50
        mode: 10                      # cyclic synchronous torque
        auto_recover: false           # a fault stays latched until an operator resets it
    ankle:
      type: elmo_canopen
      params:
        can: {interface: socketcan, channel: can0, bitrate: 1000000}
        node_id: 2
        joint: ankle
        controller_node_id: 100
        auto_recover: false
    load_cell:
      type: sri_loadcell_can
      params:
        # its own bus: the M8123B2-style start id 0x080 is the CANopen SYNC id [verify]
        can: {interface: socketcan, channel: can1, bitrate: 1000000}
        layout: m8123b2
        mode: poll
        request_id: 0x080
        data_id: 0x291
        zero_on_start: true
    imu:
      type: yost_imu_serial
      params:
        port: /dev/ttyACM0            # [verify] udev rule: /dev/yost-imu
        baudrate: 460800
        rate_hz: 750
    insole:
      type: insole_udp
      params:
        # [verify] The controller's own address on the private insole network (a
        # dedicated NIC or VLAN, docs/hardware.md): binding here keeps the receiver
        # off every other interface. Never 0.0.0.0.
        host: 192.168.87.1
        port: 9870
        sender: 192.168.87.2          # [verify] the insole computer; other sources are dropped
        # HMAC-SHA256 key as hex, the same file the insole computer's sender is given
        # (`prosthesis insole-sender --hmac-key-file ...`). The key itself never goes
        # into a config: configs are copied into every trial record.
        hmac_key_file: /etc/prosthesis/insole.key
controllers:
  knee:
    type: id_clf_qp
    fallback: {type: pd}
  ankle:
    type: ankle_setpoint_pd
    fallback: {type: ankle_setpoint_pd}
scheduler:
  rate_hz: 166
  rt: {priority: 80, cpu_affinity: [1], mlockall: true}
telemetry:
  name: ampro3
