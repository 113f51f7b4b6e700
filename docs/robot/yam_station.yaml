# The bimanual YAM station as `abc robot run --station docs/robot/yam_station.yaml` launches it: one node per
# device. Set the CAN channels, the cameras' serial numbers and the pedal's device for your station.
name: yam
nodes:
  - {name: arm-left, kind: yam-arm, rate_hz: 100, publishes: [arm/left/state], subscribes: [arms/command],
     options: {side: left, channel: can_left}}
  - {name: arm-right, kind: yam-arm, rate_hz: 100, publishes: [arm/right/state], subscribes: [arms/command],
     options: {side: right, channel: can_right}}
  - {name: camera-top, kind: d405-camera, rate_hz: 30, publishes: [camera/top], options: {role: top, serial: "000000000001"}}
  - {name: camera-left, kind: d405-camera, rate_hz: 30, publishes: [camera/left], options: {role: left, serial: "000000000002"}}
  - {name: camera-right, kind: d405-camera, rate_hz: 30, publishes: [camera/right], options: {role: right, serial: "000000000003"}}
  - {name: pedal, kind: pedal, rate_hz: 100, publishes: [pedal], options: {device: /dev/input/by-id/usb-pedal-event-kbd}}
  # for DAgger: the GELLO leader arms
  - {name: leader-left, kind: gello-leader, rate_hz: 100, publishes: [leader/left/joints],
     options: {side: left, port: /dev/ttyUSB0, ids: [1, 2, 3, 4, 5, 6, 7], gripper_ticks: [2100, 3000]}}
  - {name: leader-right, kind: gello-leader, rate_hz: 100, publishes: [leader/right/joints],
     options: {side: right, port: /dev/ttyUSB1, ids: [1, 2, 3, 4, 5, 6, 7], gripper_ticks: [2100, 3000]}}
clients:
  deploy: [arms/command]
