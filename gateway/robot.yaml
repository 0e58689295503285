# Gateway hardware configuration: the shipped default.
#
# Every back end below is the simulated twin, on 127.0.0.1 or python-can's virtual bus,
# so `comanip gateway --sim` runs anywhere. docs/hardware.md walks through the real robot;
# for it, copy this file and change the lines marked ROBOT. Keys listed under `unmeasured`
# (at the end) are placeholders that must be measured on the robot before a study.
# Loaded and checked by gateway/drivers/config.py (load_hardware_config).

odrive:
  backend: odrive_sim          # ROBOT: odrive
  interface: virtual           # ROBOT: socketcan
  channel: comanip-can0        # ROBOT: can0
  # 1 Mbit/s, not the ODrive default of 250 kbit/s: 8 axes x (200 Hz setpoints + 100 Hz
  # encoder estimates + 10 Hz heartbeats) need 334.8 kbit/s with worst-case bit stuffing
  # (33.5 % here; 134 % at 250k, 67 % at 500k). Set <odrv>.can.config.baud_rate to match.
  bitrate: 1000000
  firmware: "0.5.6"            # the ODrive v3 firmware on every board
  heartbeat_rate_ms: 100       # axis.config.can.heartbeat_rate_ms (ODrive default)
  encoder_rate_ms: 10          # axis.config.can.encoder_rate_ms (ODrive default)
  command_rate_hz: 200         # setpoint frames per axis per second; write() never exceeds it
  watchdog_timeout_s: 0.1      # axis.config.watchdog_timeout, with axis.config.enable_watchdog = True
  heartbeat_timeout_s: 0.35    # no heartbeat for this long -> heartbeat_lost fault
  encoder_timeout_s: 0.05      # no encoder estimate for this long -> encoder_stale fault
  connect_timeout_s: 1.0       # connect() waits this long for every node's first heartbeat
  enable_timeout_s: 0.5        # enable() waits this long for every axis to report closed loop
  max_bus_load: 0.5            # the loader refuses a configuration above this (worst case)
  request_style: rtr           # getters as RTR frames (every 0.5.x); dlc0 needs 0.5.5+
  # One ODrive v3 board per swerve module: axis0 drives the hub motor (wheel, velocity
  # mode), axis1 the castor motor (steering, position mode). node_id = 2 * board + axis.
  # vel_limit / pos_min / pos_max are the driver's last-resort clamps, in motor turns:
  #   wheel 2.0 turn/s = 1.04 m/s at r = 0.0825 m, above the supervisor's 0.5 m/s cap;
  #   steer 12 turn/s = 0.6 steering turn/s at 20:1, above steer_rate_max (0.5 turn/s);
  #   steer +-11 turns = +-198 deg of steering at 20:1, just past steer_min/steer_max (+-180 deg).
  axes:
    - {name: front_left_wheel,  node_id: 0, board: 0, module: front_left,  role: wheel, control: velocity, input_mode: vel_ramp,    vel_limit: 2.0}
    - {name: front_left_steer,  node_id: 1, board: 0, module: front_left,  role: steer, control: position, input_mode: passthrough, vel_limit: 12.0, pos_min: -11.0, pos_max: 11.0}
    - {name: front_right_wheel, node_id: 2, board: 1, module: front_right, role: wheel, control: velocity, input_mode: vel_ramp,    vel_limit: 2.0}
    - {name: front_right_steer, node_id: 3, board: 1, module: front_right, role: steer, control: position, input_mode: passthrough, vel_limit: 12.0, pos_min: -11.0, pos_max: 11.0}
    - {name: rear_left_wheel,   node_id: 4, board: 2, module: rear_left,   role: wheel, control: velocity, input_mode: vel_ramp,    vel_limit: 2.0}
    - {name: rear_left_steer,   node_id: 5, board: 2, module: rear_left,   role: steer, control: position, input_mode: passthrough, vel_limit: 12.0, pos_min: -11.0, pos_max: 11.0}
    - {name: rear_right_wheel,  node_id: 6, board: 3, module: rear_right,  role: wheel, control: velocity, input_mode: vel_ramp,    vel_limit: 2.0}
    - {name: rear_right_steer,  node_id: 7, board: 3, module: rear_right,  role: steer, control: position, input_mode: passthrough, vel_limit: 12.0, pos_min: -11.0, pos_max: 11.0}
  sim:
    vel_ramp_rate: 4.0         # turn/s^2 (controller.config.vel_ramp_rate): 2.1 m/s^2 at the wheel
    accel_limit: 50.0          # turn/s^2, how fast a PASSTHROUGH step is followed
    pos_gain: 20.0             # (turn/s)/turn (controller.config.pos_gain)
    wheel_coast_decel: 4.0     # turn/s^2 a disarmed hub wheel slows at: it rolls out
    steer_coast_decel: 200.0   # turn/s^2 a disarmed castor motor slows at (gearbox friction): from
                               # steer_rate_max (10 motor turn/s) it stops within 0.25 turn = 4.5 deg of steering

# Module geometry and gearing, built into gateway.config.SwerveGeometry (kinematics).
swerve:
  wheel_radius: 0.0825         # m
  wheel_gear_ratio: 1.0        # hub motor turns per wheel turn (hub motors are direct drive)
  steer_gear_ratio: 20.0       # castor motor turns per steering turn (90 deg castor gearbox)
  steer_min: -3.141592653589793
  steer_max: 3.141592653589793
  wheel_speed_max: 1.0         # m/s per module
  steer_rate_max: 3.141592653589793
  strategy: better             # better | reorient (the paper's start-stop behaviour)
  modules:
    - {name: front_left,  x: 0.30, y: 0.25,  steer_offset_turns: 0.0, steer_direction: 1, wheel_direction: 1}
    - {name: front_right, x: 0.30, y: -0.25, steer_offset_turns: 0.0, steer_direction: 1, wheel_direction: 1}
    - {name: rear_left,   x: -0.30, y: 0.25, steer_offset_turns: 0.0, steer_direction: 1, wheel_direction: 1}
    - {name: rear_right,  x: -0.30, y: -0.25, steer_offset_turns: 0.0, steer_direction: 1, wheel_direction: 1}

pneumatic:
  backend: mavlink_udp_sim     # ROBOT: mavlink_udp (to the PneuDrive bridge, docs/hardware.md)
  controller_host: 127.0.0.1   # ROBOT: the bridge SBC's address
  controller_port: 0           # 0 = the simulator picks a free port; ROBOT: 14601
  local_host: 127.0.0.1
  local_port: 0
  system_id: 1                 # the gateway
  component_id: 1
  controller_system_id: 2      # the bridge
  controller_component_id: 1
  link_id: 1
  signing_key_file: null       # ROBOT: a file with the shared 32-byte key (simulation uses a fresh random key)
  joints: [joint_0, joint_1, joint_2]   # base to tip; RS-485 addresses 0xFFFF, 0xFFFE, 0xFFFD
  chambers: 4
  min_pressure_pa: 0
  max_pressure_pa: 200000      # the regulator's ~200 kPa (paper); also the MRAC's p_max
  command_rate_hz: 200
  heartbeat_rate_hz: 10
  state_timeout_s: 0.25        # no PRESSURE_STATE from a joint for this long -> link_lost fault
  connect_timeout_s: 1.0       # connect() waits this long for every joint's first state
  disable_action: hold         # hold | vent: what disable() asks of the boards
  sim:
    tau_s: 0.08
    supply_pressure_pa: 210000
    state_rate_hz: 100
    command_timeout_s: 0.5     # the bridge's own watchdog: no command for this long -> timeout_action
    timeout_action: hold

netft:
  backend: netft_sim           # ROBOT: netft
  local_host: 127.0.0.1        # ROBOT: 0.0.0.0 or the robot PC's address on the sensor network
  stale_after_s: 0.05
  connect_timeout_s: 1.0
  sim_rate_hz: 250
  # Three ATI Mini45 through Net F/T boxes: the robot's end-effector plate and the two
  # handles. counts_per_* are cfgcpf / cfgcpt from each box's netftapi2.xml.
  sensors:
    - {name: robot,        host: 127.0.0.1, port: 0, counts_per_force: 1000000, counts_per_torque: 1000000, force_units: N, torque_units: N-m}
    - {name: handle_left,  host: 127.0.0.1, port: 0, counts_per_force: 1000000, counts_per_torque: 1000000, force_units: N, torque_units: N-m}
    - {name: handle_right, host: 127.0.0.1, port: 0, counts_per_force: 1000000, counts_per_torque: 1000000, force_units: N, torque_units: N-m}

poses:
  backend: sim                 # ROBOT: libsurvive or openvr
  stale_after_s: 0.1
  world_from_tracking: [0, 0, 0, 0, 0, 0, 1]   # measured at setup (docs/hardware.md)
  # base -> link_1 -> link_2 -> end_effector give the three joints' (u, v); two more on the CMO.
  trackers:
    - {name: base,         serial: null}       # ROBOT: LHR-xxxxxxxx serials
    - {name: link_1,       serial: null}
    - {name: link_2,       serial: null}
    - {name: end_effector, serial: null}
    - {name: cmo_left,     serial: null}
    - {name: cmo_right,    serial: null}

unmeasured:
  - swerve.wheel_radius
  - swerve.steer_gear_ratio
  - swerve.modules
  - odrive.axes
  - netft.sensors
  - poses.world_from_tracking
