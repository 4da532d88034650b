# One test object in front of the right arm: the demo's single-object scene.
# Every field not given here takes its default (drake_grasp.scenario.Scenario).
objects:
  - {model: mug_tall, x: 0.65, y: -0.05, yaw: 0.4}
seed: 0
