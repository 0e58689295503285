# An operator script that runs a whole session without a person at the console: tests, the demo.
# Rules look at the session, not at a position in this list, so the same script carries a session
# through a server kill and restart (see experiment_server/console.py).

# The robot: clear a latched stop (e.g. the deadman after a server crash), then arm it.
- {when: {gateway: ESTOP}, do: gateway, args: {command: clear_estop}}
- {when: {gateway: DISARMED}, do: gateway, args: {command: arm}}
# The procedure.
- {when: {state: consent}, do: consent}
- {when: {state: familiarization}, after_s: 0.1, do: end_familiarization}
- {when: {state: support_removal, robot_ready: true, headset: true}, do: confirm_support_removed}
- {when: {state: support_return}, do: confirm_support_returned}
# After a restart (or a dropped headset) the session waits paused: resume once all is ready.
- {when: {paused: true, robot_ready: true, headset: true}, after_s: 0.1, do: resume}
