# An object wider than the gripper's 9 cm opening in every direction (14.9 x 12.3 cm): it is left on the
# table with that reason, beside a can that is cleared.
objects:
  - {model: box_large, x: 0.66, y: -0.08, yaw: 0.3}
  - {model: can_soup, x: 0.60, y: 0.12, yaw: 0.0}
seed: 0
