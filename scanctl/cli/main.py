"""``scanctl``: the command line of the controller runtime."""

from __future__ import annotations

import argparse

from plant_sim.commands import add_model_commands, run_cli
from scanctl.cli.commission import add_commission_command
from scanctl.cli.drivers import add_drivers_commands
from scanctl.cli.identify import add_identify_command
from scanctl.cli.lab import add_lab_command
from scanctl.cli.plan import add_plan_command
from scanctl.cli.run import add_run_command
from scanctl.cli.schema import add_schema_command
from scanctl.cli.service import add_daemon_commands
from scanctl.cli.study import add_study_command
from scanctl.cli.tune import add_tune_command

__all__ = ["parser", "main"]


def parser() -> argparse.ArgumentParser:
    """The ``scanctl`` argument parser with every subcommand."""
    p = argparse.ArgumentParser(prog="scanctl", description="Controller runtime for piezo tube scanners")
    sub = p.add_subparsers(dest="cmd", required=True)
    add_model_commands(sub)
    add_plan_command(sub)
    add_run_command(sub)
    add_tune_command(sub)
    add_identify_command(sub)
    add_commission_command(sub)
    add_daemon_commands(sub)
    add_lab_command(sub)
    add_study_command(sub)
    add_schema_command(sub)
    add_drivers_commands(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    """Run ``scanctl`` with ``argv`` (default: the process's arguments); returns the exit code."""
    return run_cli(parser(), argv)

