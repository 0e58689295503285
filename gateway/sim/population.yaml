# Simulated participants (gateway/sim/population.py). Not fitted yet: starting values.
values:
  duration_base_s: 3.3
  duration_per_m_s: 2.0
  pace_sd: 0.35
  duration_sd: 0.3
  reaction_mean_s: 0.35
  reaction_between_sd_s: 0.06
  reaction_within_sd_s: 0.08
  k_hand_sd: 0.25
  force_max_n: 40.0
  force_max_sd_n: 6.0
  wobble: 0.3
  wobble_between_sd: 0.5
  split_diagonal: 0.25
  split_concentration: 4.0
  k_y_scale: 1.8
  bellows_bias: 0.0
provenance:
  fitted: not fitted
