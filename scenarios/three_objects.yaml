# Three test objects to clear from the table (the demo's default scene): a can, a mug and a bottle,
# about 12 cm apart, all within reach of the right arm.
objects:
  - {model: can_soup, x: 0.62, y: -0.20, yaw: 0.3}
  - {model: mug_classic, x: 0.70, y: -0.04, yaw: -0.6}
  - {model: bottle_water, x: 0.60, y: 0.10, yaw: 0.0}
seed: 0
