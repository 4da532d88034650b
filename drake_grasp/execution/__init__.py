"""Execution: the PR2 model, its control, the IK feasibility filter, the grasp executive and the judged outcome."""
