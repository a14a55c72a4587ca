"""The ``scanctl`` command line: one module per command group (plan, run, tune, the service)."""

from scanctl.cli.main import main, parser

__all__ = ["main", "parser"]
