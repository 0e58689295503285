# An operator script that runs a whole session without a person at the console: tests, the demo.
# Rules look at the session, not at a position in this list, so the same script carries a session
# through a server kill and restart (see experiment_server/console.py). It works with
# `comanip gateway --sim` and with experiment_server/testing/sim_gateway.py.

# A latched stop (e.g. the gateway's deadman after a server crash) is cleared; a disarmed robot is
# armed once the server has applied a condition (set, MRAC settled and frozen, p_{b->e,0} zeroed).
- {when: {gateway: ESTOP}, do: gateway, args: {command: clear_estop}}
- {when: {gateway: DISARMED, state: [familiarization, applying_condition, support_removal, task_pause, support_return, tlx]}, after_s: 0.1, do: gateway, args: {command: arm}}
# The procedure.
- {when: {state: consent}, do: consent}
- {when: {state: familiarization, robot_ready: true}, after_s: 0.2, do: end_familiarization}
- {when: {state: support_removal, robot_ready: true, headset: true}, do: confirm_support_removed}
- {when: {state: support_return}, after_s: 0.2, do: confirm_support_returned}  # putting the support back takes a moment
# After a restart (or a dropped headset, or a stopped robot) the session waits paused. Where the robot is in use
# (familiarization to the last task) the server first applies the condition again and arms it: resume once it is
# done and all is ready. Where it is not (consent, the surveys, putting the support back, the TLX) the headset is enough.
- {when: {paused: true, robot_ready: true, headset: true, applying: false}, after_s: 0.1, do: resume}
- {when: {paused: true, state: [consent, pre_survey, support_return, tlx, post_survey], headset: true}, after_s: 0.1, do: resume}
