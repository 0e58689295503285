# Simulated participants (gateway/sim/population.py), fitted to the paper's HSR table by `python -m comanip.calibrate`;
# see docs/simulation.md. Edit by re-running the fit, not by hand.
values:
  duration_base_s: 0.939575
  duration_per_m_s: 1.793277
  pace_sd: 0.746763
  duration_sd: 0.640082
  reaction_mean_s: 0.35
  reaction_between_sd_s: 0.06
  reaction_within_sd_s: 0.08
  k_hand_sd: 0.25
  force_max_n: 117.074212
  force_max_sd_n: 8.0
  wobble: 0.326213
  wobble_between_sd: 0.5
  split_diagonal: 0.25
  split_concentration: 4.0
  k_y_scale: 9.234647
  bellows_bias: -0.149729
provenance:
  fitted: fitted 2026-12-17 by python -m comanip.calibrate --participants 19 --sets
    2 --seed 2024 (round 2 of 8, the nearest the targets)
  targets: the seed paper's HSR (setting B) completion-time table and overall scaled
    path length
  target_values:
    x: 5.05
    x-/x+: 1.057
    y/x: 1.2
    xy/x: 1.3861
    sd: 2.3
    path-1: 0.26
  residuals:
    x: -0.0112
    x-/x+: 0.05
    y/x: -0.0007
    xy/x: 0.0117
    sd: -0.0799
    path-1: -0.0488
  converged: false
  history:
  - round: 1
    x: 5.0149
    x-/x+: 1.1535
    y/x: 1.2214
    xy/x: 1.418
    sd: 2.3026
    path-1: 0.2539
    score: 1.826
    values:
      duration_base_s: 0.935
      duration_per_m_s: 1.8131
      force_max_n: 117.6477
      k_y_scale: 9.3495
      bellows_bias: -0.0961
      pace_sd: 0.7474
      duration_sd: 0.6406
      wobble: 0.3209
  - round: 2
    x: 4.9936
    x-/x+: 1.1099
    y/x: 1.1991
    xy/x: 1.4024
    sd: 2.1163
    path-1: 0.2473
    score: 1.001
    values:
      duration_base_s: 0.9396
      duration_per_m_s: 1.7933
      force_max_n: 117.0742
      k_y_scale: 9.2346
      bellows_bias: -0.1497
      pace_sd: 0.7468
      duration_sd: 0.6401
      wobble: 0.3262
  - round: 3
    x: 5.3749
    x-/x+: 1.0428
    y/x: 1.1364
    xy/x: 1.3864
    sd: 2.5147
    path-1: 0.3073
    score: 1.287
    values:
      duration_base_s: 0.9645
      duration_per_m_s: 1.8261
      force_max_n: 114.0435
      k_y_scale: 9.2378
      bellows_bias: -0.1946
      pace_sd: 0.7916
      duration_sd: 0.6785
      wobble: 0.3666
  - round: 4
    x: 4.7133
    x-/x+: 1.0387
    y/x: 1.3139
    xy/x: 1.5605
    sd: 2.1671
    path-1: 0.2697
    score: 2.516
    values:
      duration_base_s: 0.9497
      duration_per_m_s: 1.7971
      force_max_n: 115.8313
      k_y_scale: 9.4776
      bellows_bias: -0.1879
      pace_sd: 0.775
      duration_sd: 0.6643
      wobble: 0.3443
  - round: 5
    x: 4.7078
    x-/x+: 1.0732
    y/x: 1.2616
    xy/x: 1.4788
    sd: 2.1141
    path-1: 0.2633
    score: 1.355
    values:
      duration_base_s: 0.9651
      duration_per_m_s: 1.3851
      force_max_n: 113.9813
      k_y_scale: 9.2792
      bellows_bias: -0.1541
      pace_sd: 0.7859
      duration_sd: 0.6736
      wobble: 0.3401
  - round: 6
    x: 5.4482
    x-/x+: 1.1211
    y/x: 1.166
    xy/x: 1.3653
    sd: 2.4948
    path-1: 0.2463
    score: 1.577
    values:
      duration_base_s: 1.1368
      duration_per_m_s: 1.4029
      force_max_n: 96.7656
      k_y_scale: 9.1112
      bellows_bias: -0.1653
      pace_sd: 0.9567
      duration_sd: 0.82
      wobble: 0.3385
  - round: 7
    x: 4.8301
    x-/x+: 1.0357
    y/x: 1.3293
    xy/x: 1.45
    sd: 2.3305
    path-1: 0.2414
    score: 2.156
    values:
      duration_base_s: 1.071
      duration_per_m_s: 1.3694
      force_max_n: 102.7033
      k_y_scale: 9.1726
      bellows_bias: -0.2724
      pace_sd: 0.8942
      duration_sd: 0.7664
      wobble: 0.3428
  - round: 8
    x: 5.3359
    x-/x+: 0.9834
    y/x: 1.1526
    xy/x: 1.4181
    sd: 2.5345
    path-1: 0.3075
    score: 1.392
    values:
      duration_base_s: 1.0877
      duration_per_m_s: 1.2518
      force_max_n: 101.1325
      k_y_scale: 8.9561
      bellows_bias: -0.2541
      pace_sd: 0.886
      duration_sd: 0.7595
      wobble: 0.4075
