# The task vocabulary and workspace of the paper (Cordon, Moss et al., "Leveraging Passive
# Compliance of Soft Robotics for Physical Human-Robot Collaborative Manipulation").
#
# Frame: right-handed, z up, +x forward, +y left; distances in metres, yaw in degrees.
# The list order below is the rank order: ranks are lexicographic by position in this list.
# Of the 8! = 40,320 orderings, 5,664 keep the CMO inside the 2 m x 2 m region.
name: paper
tasks:
  - {name: t_x+,   dx:  1, dy:  0}   # forward
  - {name: t_x-,   dx: -1, dy:  0}   # back
  - {name: t_y+,   dx:  0, dy:  1}   # left
  - {name: t_y-,   dx:  0, dy: -1}   # right
  - {name: t_xy++, dx:  1, dy:  1}   # forward and left
  - {name: t_xy--, dx: -1, dy: -1}   # back and right
  - {name: t_xy+-, dx:  1, dy: -1}   # forward and right
  - {name: t_xy-+, dx: -1, dy:  1}   # back and left
workspace:
  # The closed region [-1, 1] m x [-1, 1] m centred on the start: the 3 x 3 grid of the
  # paper's task-space figure.
  half_extent_x: 1
  half_extent_y: 1
# The eight tasks add up to zero, so every valid set starts and ends at the centre.
end_at_start: true
