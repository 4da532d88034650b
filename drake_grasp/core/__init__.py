"""Collaborative grasp-planning core (placeholder; filled in below)."""
