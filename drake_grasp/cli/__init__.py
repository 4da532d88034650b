"""The ``drake-grasp`` command line (:mod:`drake_grasp.cli.main`)."""

from drake_grasp.cli.main import build_parser, main

__all__ = ["build_parser", "main"]
