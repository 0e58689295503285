# The study of the paper (Cordon, Moss et al., "Leveraging Passive Compliance of Soft Robotics
# for Physical Human-Robot Collaborative Manipulation"), as a comanip study file.
#
# Every value the paper gives is used as given. Every value it does not give is marked
# "CHOSEN:" with the reason. Frame: right-handed, z up, +x forward, +y left, metres; yaw in
# degrees, counter-clockwise positive. Durations are seconds of the real study; the server's
# --time-scale multiplies them (tests and the demo run the same file faster).

study:
  name: paper-hsr-comanip
  version: 1
  # CHOSEN: the paper does not publish a seed. Any fixed integer makes every participant's
  # plan (task order of each set, condition order) reproducible from (seed, participant).
  seed: 20250101

consent:
  # CHOSEN: the paper's IRB forms (consent, audio/video/photo release) are not published.
  # The server records this version and the time consent was given, never a name.
  form_version: "BYU-IRB-comanip-consent-v1"

# The task vocabulary and workspace (parsed by task_sets): the eight planar translations of
# +-1 m along x, y and the diagonals, kept inside the 2 m x 2 m region around the start;
# 5,664 of the 40,320 orderings qualify. The paper: "The order of the presented tasks were
# randomized for each set"; each set is drawn uniformly from the valid orderings.
task_sets:
  name: paper
  tasks:
    - {name: t_x+,   dx:  1, dy:  0}
    - {name: t_x-,   dx: -1, dy:  0}
    - {name: t_y+,   dx:  0, dy:  1}
    - {name: t_y-,   dx:  0, dy: -1}
    - {name: t_xy++, dx:  1, dy:  1}
    - {name: t_xy--, dx: -1, dy: -1}
    - {name: t_xy+-, dx:  1, dy: -1}
    - {name: t_xy-+, dx: -1, dy:  1}
  workspace: {half_extent_x: 1, half_extent_y: 1}
  # The paper: "participants would start and end each set in the center of the workspace".
  end_at_start: true

# Where the workspace centre is in the world frame of the gateway's poses. Goals are the
# centre plus the set's waypoints.
workspace_origin:
  x: 0.0
  y: 0.0
  yaw_deg: 0.0
  # CHOSEN: the paper gives no carrying height; the goal CMO is drawn at a comfortable
  # carrying height (the CMO is held at its handles). Only the headset uses it.
  goal_z: 0.9

# The paper: "Participants performed a total of 16 sets".
sets_per_participant: 16
# A participant's 16 sets are always 16 different task orders. CHOSEN: the paper does not say
# whether sets were reused across participants; they may be (19 x 16 = 304 draws of 5,664).
unique_sets_across_participants: false

# The paper varies "the manipulator's relative stiffness as well as the spatial reference point
# used for the displacement-based controller" between sets, and analyses "six of the 16 sets
# ... that had consistent parameters (i.e., the center of the CMO acting as the spatial
# reference point ... and a constant stiffness setting)". Its tables call that setting B.
#
# CHOSEN: the other conditions are not published. Here the two varied factors are crossed:
# stiffness {soft, medium, stiff} x reference point {cmo_centre, end_effector}. B (medium,
# cmo_centre) is run in 6 sets, each of the other five combinations in 2 sets: 6 + 5 x 2 = 16.
# Stiffness preset names are those the gateway knows (gateway/config.py STIFFNESS_PRESETS).
#
# CHOSEN: k_p and delta_db are not given in the paper. k_p = 2.5 1/s reaches v_max = 0.5 m/s
# at 0.2 m past the deadband; delta_db = 0.05 m sits above tracker noise and arm sag. The
# deadband is rectangular (the paper's, discussed in its Motion section); v_max = 0.5 m/s is
# the paper's safety limit.
conditions:
  - {name: B,            stiffness_preset: medium, reference_point: cmo_centre,   k_p: 2.5, deadband_shape: rectangular, deadband_m: 0.05, v_max_mps: 0.5}
  - {name: soft-centre,  stiffness_preset: soft,   reference_point: cmo_centre,   k_p: 2.5, deadband_shape: rectangular, deadband_m: 0.05, v_max_mps: 0.5}
  - {name: stiff-centre, stiffness_preset: stiff,  reference_point: cmo_centre,   k_p: 2.5, deadband_shape: rectangular, deadband_m: 0.05, v_max_mps: 0.5}
  - {name: medium-ee,    stiffness_preset: medium, reference_point: end_effector, k_p: 2.5, deadband_shape: rectangular, deadband_m: 0.05, v_max_mps: 0.5}
  - {name: soft-ee,      stiffness_preset: soft,   reference_point: end_effector, k_p: 2.5, deadband_shape: rectangular, deadband_m: 0.05, v_max_mps: 0.5}
  - {name: stiff-ee,     stiffness_preset: stiff,  reference_point: end_effector, k_p: 2.5, deadband_shape: rectangular, deadband_m: 0.05, v_max_mps: 0.5}

# The condition of each of the 16 sets, in the base order, and how the order varies across
# participants. CHOSEN: the paper does not say how the condition order was varied;
# counterbalanced = a balanced Latin square over the 16 set positions, participant k (in
# enrolment order) gets row k mod 16, so 16 participants balance position and carry-over.
condition_order:
  scheme: counterbalanced
  sets: [B, soft-centre, B, stiff-centre, medium-ee, B, soft-ee, stiff-ee,
         B, soft-centre, stiff-centre, B, medium-ee, soft-ee, B, stiff-ee]

# How a condition is applied on the gateway, step by step, each command waiting for its ack (a
# refused step is asked again every condition_retry_s; set_condition and zero are refused while the
# base moves). The paper: with the arm attached to the object "the adaptive gain for MRAC would
# build ... until the joint angles reached steady state. Subsequently, the gain was set to zero".
# Changing the condition drops the controller's rest pose p_{b->e,0}, so it is captured again (zero).
# CHOSEN: the settling time (the paper gives none), 2 s; it is a procedure wait, so the time scale
# shortens it in tests.
condition_change:
  - set_condition
  - mrac_settle
  - {wait_s: 2.0}
  - mrac_freeze
  - zero

# The sets that enter the paper's comparison: those run under B.
analysis:
  conditions: [B]

familiarization:
  # The paper: "participants were allowed up to five minutes to familiarize themselves".
  limit_s: 300
  # CHOSEN: the paper does not say which setting the familiarization ran under; B, the
  # analysed setting.
  condition: B

timing:
  # The paper: "short five-second pauses between each task".
  pause_between_tasks_s: 5
  # CHOSEN: how long to wait before asking the gateway again when it refuses a condition
  # (it refuses while the base moves) or does not answer.
  condition_retry_s: 1.0

# CHOSEN: the paper's completion rule (how close, for how long) is not given; the Unity app
# managed it. 5 cm and 5 degrees are well inside the 1 m task and what a participant can see
# in VR; the CMO must stay there 0.5 s so that passing through the goal does not count.
# The completion time is go -> the moment the CMO entered the tolerance for the dwell that
# completed the task (the dwell confirms, it is not part of the time).
completion:
  position_tolerance_m: 0.05
  yaw_tolerance_deg: 5.0
  dwell_s: 0.5

questionnaires:
  # The paper: a pre-study survey "gauging their impressions of the robot as a partner", with
  # Freeman et al.'s semantic differential items (its table lists the ten pairs below, asked
  # both before and after) and a 5-point Likert item on the partner's strength (asked before
  # and after). The wording of the semantic differential prompt is the paper's example.
  pre:
    title: Pre-study survey
    items:
      - {id: trustworthy, scale: semantic_differential_7, anchor_low: Untrustworthy, anchor_high: Trustworthy, text: "Please rate your partner on a scale from one to seven."}
      - {id: safe,        scale: semantic_differential_7, anchor_low: Dangerous,     anchor_high: Safe,        text: "Please rate your partner on a scale from one to seven."}
      - {id: reliable,    scale: semantic_differential_7, anchor_low: Unreliable,    anchor_high: Reliable,    text: "Please rate your partner on a scale from one to seven."}
      - {id: careful,     scale: semantic_differential_7, anchor_low: Careless,      anchor_high: Careful,     text: "Please rate your partner on a scale from one to seven."}
      - {id: experienced, scale: semantic_differential_7, anchor_low: Inexperienced, anchor_high: Experienced, text: "Please rate your partner on a scale from one to seven."}
      - {id: qualified,   scale: semantic_differential_7, anchor_low: Unqualified,   anchor_high: Qualified,   text: "Please rate your partner on a scale from one to seven."}
      - {id: skilled,     scale: semantic_differential_7, anchor_low: Unskilled,     anchor_high: Skilled,     text: "Please rate your partner on a scale from one to seven."}
      - {id: competent,   scale: semantic_differential_7, anchor_low: Incompetent,   anchor_high: Competent,   text: "Please rate your partner on a scale from one to seven."}
      - {id: intelligent, scale: semantic_differential_7, anchor_low: Unintelligent, anchor_high: Intelligent, text: "Please rate your partner on a scale from one to seven."}
      - {id: expert,      scale: semantic_differential_7, anchor_low: Inexpert,      anchor_high: Expert,      text: "Please rate your partner on a scale from one to seven."}
      # CHOSEN wording: the paper reports "confidence in their partner's strength" on a 5-point
      # Likert scale before and after, without the item's text.
      - {id: strength, scale: likert_5, anchor_low: Not at all, anchor_high: Very, text: "How confident are you in your partner's strength to carry its end of the object?"}

  # The paper: a post-study survey "regarding their experience and their perceptions of the
  # robot partner": the same ten semantic differential pairs, then 5-point Likert items.
  post:
    title: Post-study survey
    items:
      - {id: trustworthy, scale: semantic_differential_7, anchor_low: Untrustworthy, anchor_high: Trustworthy, text: "Please rate your partner on a scale from one to seven."}
      - {id: safe,        scale: semantic_differential_7, anchor_low: Dangerous,     anchor_high: Safe,        text: "Please rate your partner on a scale from one to seven."}
      - {id: reliable,    scale: semantic_differential_7, anchor_low: Unreliable,    anchor_high: Reliable,    text: "Please rate your partner on a scale from one to seven."}
      - {id: careful,     scale: semantic_differential_7, anchor_low: Careless,      anchor_high: Careful,     text: "Please rate your partner on a scale from one to seven."}
      - {id: experienced, scale: semantic_differential_7, anchor_low: Inexperienced, anchor_high: Experienced, text: "Please rate your partner on a scale from one to seven."}
      - {id: qualified,   scale: semantic_differential_7, anchor_low: Unqualified,   anchor_high: Qualified,   text: "Please rate your partner on a scale from one to seven."}
      - {id: skilled,     scale: semantic_differential_7, anchor_low: Unskilled,     anchor_high: Skilled,     text: "Please rate your partner on a scale from one to seven."}
      - {id: competent,   scale: semantic_differential_7, anchor_low: Incompetent,   anchor_high: Competent,   text: "Please rate your partner on a scale from one to seven."}
      - {id: intelligent, scale: semantic_differential_7, anchor_low: Unintelligent, anchor_high: Intelligent, text: "Please rate your partner on a scale from one to seven."}
      - {id: expert,      scale: semantic_differential_7, anchor_low: Inexpert,      anchor_high: Expert,      text: "Please rate your partner on a scale from one to seven."}
      # The four statements of the paper's Likert figure, verbatim. CHOSEN anchors: the paper
      # shows the 5-point scale without its labels; agreement anchors suit statements.
      - {id: rely,        scale: likert_5, anchor_low: Strongly disagree, anchor_high: Strongly agree, text: "I felt I could rely on my partner to do what they were supposed to."}
      - {id: smooth,      scale: likert_5, anchor_low: Strongly disagree, anchor_high: Strongly agree, text: "The interaction with my partner flowed smoothly."}
      - {id: move_freely, scale: likert_5, anchor_low: Strongly disagree, anchor_high: Strongly agree, text: "We each got to move how we wanted."}
      - {id: too_slow,    scale: likert_5, anchor_low: Strongly disagree, anchor_high: Strongly agree, text: "My partner went slower than I wanted to."}
      # The paper's example of a question item, verbatim, with its anchors "Not at all" - "Very".
      - {id: responsive,  scale: likert_5, anchor_low: Not at all, anchor_high: Very, text: "How responsive was your partner to the motions that you made?"}
      # CHOSEN wording for the other items the text reports (strength, object handling
      # confidence, adaptation speed, satisfaction, consistency) without giving their text.
      - {id: strength,    scale: likert_5, anchor_low: Not at all, anchor_high: Very, text: "How confident are you in your partner's strength to carry its end of the object?"}
      - {id: handling_confidence, scale: likert_5, anchor_low: Not at all, anchor_high: Very, text: "How confident were you in your partner's ability to handle the object?"}
      - {id: adaptation_speed,    scale: likert_5, anchor_low: Not at all, anchor_high: Very, text: "How quickly did your partner adapt to the motions that you made?"}
      - {id: satisfaction, scale: likert_5, anchor_low: Not at all, anchor_high: Very, text: "How satisfied were you with the interaction with your partner?"}
      - {id: consistent,   scale: likert_5, anchor_low: Not at all, anchor_high: Very, text: "How consistent was your partner's behaviour from task to task?"}

  # The paper: "The NASA Task Load Index (NASA-TLX) was administered after each set". Six
  # subscales 0-100 in steps of 5, Performance anchored Good (0) -> Poor (100).
  tlx:
    after_each_set: true
    # CHOSEN: the paper does not say whether the TLX was weighted. The 15 pairwise comparisons
    # are asked once, after the first set, and those weights score every set (asking them 16
    # times tires participants); raw TLX is stored for every set as well.
    weighting: first_set

# What leaves the operator PC about people (docs/security.md, "Privacy"). CHOSEN: the paper
# says nothing about it; these are the safe defaults, the same as leaving this section out.
privacy:
  # Free text typed at the console (notes, abort and pause reasons) is kept verbatim in study.db
  # on this PC (the operator needs it; `comanip participant withdraw` erases it) and is written as
  # "[redacted]" in exports, tables/, session.mcap and session.rrd, which are copied to analysts
  # and archives. `keep` writes it verbatim everywhere.
  free_text: redact
  reason: "Notes may name or describe a person; the recordings and tables are shared, the database is not."
  # label: manifest.json names this PC by a digest of its host name (or COMANIP_HOST_NAME);
  # record: by its host name, which may name a person ("janes-laptop").
  host_name: label
