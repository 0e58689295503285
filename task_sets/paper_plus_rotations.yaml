# A 12-task vocabulary: the paper's eight translations plus four in-place rotations about z
# (Shaw's human-human study also had rotation tasks). 12! = 479,001,600 orderings, far too
# many to list; `comanip tasksets count --spec` counts them exactly.
#
# Frame: right-handed, z up, +x forward, +y left; metres; yaw in degrees, counter-clockwise
# positive, accumulated without wrapping.
name: paper-plus-rotations
tasks:
  - t_x+
  - t_x-
  - t_y+
  - t_y-
  - t_xy++
  - t_xy--
  - t_xy+-
  - t_xy-+
  - {name: t_yaw+90,  dx: 0, dy: 0, dyaw:   90}
  - {name: t_yaw-90,  dx: 0, dy: 0, dyaw:  -90}
  - {name: t_yaw+180, dx: 0, dy: 0, dyaw:  180}
  - {name: t_yaw-180, dx: 0, dy: 0, dyaw: -180}
workspace:
  half_extent_x: 1
  half_extent_y: 1
  half_extent_yaw: 180   # the CMO never turns more than half a turn either way from the start
end_at_start: true
