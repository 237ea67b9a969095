"""``clutchd calibrate``: a new vehicle's config overlay from its own logs (issue 16)."""

from clutchd.calibrate.cli import add_subparser, run

__all__ = ["add_subparser", "run"]
