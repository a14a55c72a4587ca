"""``scanctl``: the command line of the controller runtime."""

from __future__ import annotations

import argparse

from plant_sim.commands import add_model_commands, run_cli

from .client import add_daemon_commands
from .plan_cmd import add_plan_command
from .run_cmd import add_run_command
from .tune_cmd import add_tune_command


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="scanctl", description="Controller runtime for piezo tube scanners")
    sub = p.add_subparsers(dest="cmd", required=True)
    add_model_commands(sub)
    add_plan_command(sub)
    add_run_command(sub)
    add_tune_command(sub)
    add_daemon_commands(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    return run_cli(parser(), argv)


if __name__ == "__main__":
    raise SystemExit(main())
