# Light clutter: five test objects at least 3 cm apart (surface to surface), mixed classes and sizes.
objects:
  - {model: can_soda_sleek, x: 0.58, y: -0.22, yaw: 0.0}
  - {model: tumbler_water, x: 0.72, y: -0.20, yaw: 0.0}
  - {model: box_tea, x: 0.62, y: -0.06, yaw: 0.5}
  - {model: jar_jam, x: 0.76, y: 0.02, yaw: 0.0}
  - {model: cup_paper, x: 0.60, y: 0.11, yaw: 0.0}
seed: 0
