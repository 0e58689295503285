"""Pure simulation of the robot and the participant (no I/O; time is passed in)."""
