"""comanip: the command line that ties the rooms together (see docs/architecture.md)."""

__version__ = "0.1.0"
