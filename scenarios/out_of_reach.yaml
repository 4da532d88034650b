# A bottle at the far end of the table, in the camera's view but beyond the right arm's reach: it is left
# with the reason "out of reach", beside a can that is cleared.
objects:
  - {model: bottle_beer, x: 0.95, y: 0.25, yaw: 0.0}
  - {model: can_soup, x: 0.62, y: -0.12, yaw: 0.0}
seed: 0
