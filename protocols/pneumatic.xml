<?xml version="1.0"?>
<!--
  comanip pneumatic link: a private MAVLink 2 dialect between the gateway and the
  pressure controller (a bridge in front of the PneuDrive boards, or the simulator).

  Message IDs 58800-58819 are this dialect's block. They are not registered with
  MAVLink: pymavlink's all.xml lists public blocks up to 52000-52099 (csAirLink)
  plus 60000-60099 (storm32, AVSSUAS) and says the next public allocation starts at
  52100, so a block just under 60000 is the last the public growth would reach. The
  link carries only this dialect; a clash would matter only if it were bridged into
  a common-dialect network, which it must not be.

  Rules of the link (docs/hardware.md, protocols/pneumatic.py):
  * MAVLink 2 only, every frame signed with the 32-byte key shared out of band
    (never sent over the link); unsigned and badly signed frames are dropped and counted.
  * Pressures are gauge pressures in pascal, 4 chambers per joint (one PneuDrive board
    per joint), chamber order as wired on the board (ADC channels 0..3).
  * Times are each sender's monotonic clock in nanoseconds.
  Regenerate the Python module after any change: python -m protocols.pneumatic_gen
-->
<mavlink>
  <version>1</version>
  <dialect>1</dialect>
  <enums>
    <enum name="PNEU_MODE">
      <description>What a joint's board does with its valves.</description>
      <entry value="0" name="PNEU_MODE_VENT">
        <description>All chambers vented (valves to -400, the PneuDrive boot state): the arm goes limp.</description>
      </entry>
      <entry value="1" name="PNEU_MODE_HOLD">
        <description>Track the last accepted setpoint; what the bridge does when commands stop.</description>
      </entry>
      <entry value="2" name="PNEU_MODE_TRACK">
        <description>Track the setpoints of this command.</description>
      </entry>
    </enum>
    <enum name="PNEU_FAULT" bitmask="true">
      <description>Conditions the controller reports (any set bit needs attention).</description>
      <entry value="1" name="PNEU_FAULT_COMMAND_TIMEOUT">
        <description>No valid command for the controller's timeout; it applied its timeout action.</description>
      </entry>
      <entry value="2" name="PNEU_FAULT_SETPOINT_CLAMPED">
        <description>A setpoint was outside the controller's limits and was clamped.</description>
      </entry>
      <entry value="4" name="PNEU_FAULT_OVERPRESSURE">
        <description>A measured pressure is above the controller's maximum.</description>
      </entry>
      <entry value="8" name="PNEU_FAULT_SENSOR_RANGE">
        <description>A pressure sensor reads outside its valid range (10-bit ADC value above 1023 or below the 0 psi code).</description>
      </entry>
      <entry value="16" name="PNEU_FAULT_BOARD_LOST">
        <description>The bridge lost RS-485 contact with this joint's board.</description>
      </entry>
      <entry value="32" name="PNEU_FAULT_SUPPLY_LOW">
        <description>The supply cannot reach the setpoint (setpoint above supply pressure).</description>
      </entry>
    </enum>
    <enum name="PNEU_ROLE">
      <description>Who sends a PNEU_HEARTBEAT.</description>
      <entry value="1" name="PNEU_ROLE_GATEWAY">
        <description>The robot PC's gateway.</description>
      </entry>
      <entry value="2" name="PNEU_ROLE_CONTROLLER">
        <description>The pressure controller (bridge or simulator).</description>
      </entry>
    </enum>
  </enums>
  <messages>
    <message id="58800" name="PNEU_HEARTBEAT">
      <description>Liveness and configuration, 10 Hz from both ends.</description>
      <field type="uint64_t" name="time_ns" units="ns">Sender's monotonic clock.</field>
      <field type="float" name="max_pressure" units="Pa">Highest setpoint the sender enforces.</field>
      <field type="uint16_t" name="fault_flags" enum="PNEU_FAULT" display="bitmask">Union of the joints' faults.</field>
      <field type="uint8_t" name="role" enum="PNEU_ROLE">Sender role.</field>
      <field type="uint8_t" name="num_joints">Joints (boards) served.</field>
      <field type="uint8_t" name="chambers_per_joint">Chambers per joint (4).</field>
    </message>
    <message id="58801" name="PRESSURE_COMMAND">
      <description>Chamber pressure setpoints for one joint (gateway to controller).</description>
      <field type="uint64_t" name="time_ns" units="ns">Sender's monotonic clock.</field>
      <field type="uint32_t" name="command_seq">Counts every command sent; echoed in PRESSURE_STATE.</field>
      <field type="float[4]" name="pressure" units="Pa">Gauge pressure setpoints, chambers 0..3.</field>
      <field type="uint8_t" name="target_system">Controller system ID.</field>
      <field type="uint8_t" name="target_component">Controller component ID.</field>
      <field type="uint8_t" name="joint">Joint index, 0 at the base.</field>
      <field type="uint8_t" name="mode" enum="PNEU_MODE">What the board should do.</field>
    </message>
    <message id="58802" name="PRESSURE_STATE">
      <description>One joint's measured state (controller to gateway), at the controller's state rate.</description>
      <field type="uint64_t" name="time_ns" units="ns">Controller's monotonic clock at the measurement.</field>
      <field type="uint32_t" name="last_command_seq">command_seq of the last command applied to this joint.</field>
      <field type="float[4]" name="pressure" units="Pa">Measured gauge pressures, chambers 0..3.</field>
      <field type="float[4]" name="setpoint" units="Pa">Setpoints being tracked, after the controller's clamps.</field>
      <field type="int16_t[4]" name="valve">Valve commands, -400 (vent) .. 400 (fill), PneuDrive units.</field>
      <field type="uint16_t" name="fault_flags" enum="PNEU_FAULT" display="bitmask">This joint's faults.</field>
      <field type="uint8_t" name="joint">Joint index, 0 at the base.</field>
      <field type="uint8_t" name="mode" enum="PNEU_MODE">What the board is doing.</field>
    </message>
  </messages>
</mavlink>
