"""Test-session set-up: the allocator setting every drake-grasp command uses (drake_grasp.allocator), so that
the tests run the code as the commands do, and at their speed."""

from drake_grasp.allocator import tune_allocator

tune_allocator()
