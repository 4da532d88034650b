# An object at the far left corner of the table, beyond the right arm's reach: it is left with the reason
# "out of reach", beside a can that is cleared.
objects:
  - {model: bottle_beer, x: 0.98, y: 0.52, yaw: 0.0}
  - {model: can_soup, x: 0.62, y: -0.12, yaw: 0.0}
seed: 0
