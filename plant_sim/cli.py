"""``plant-sim``: build tube models, and serve the simulated plant over Zenoh (SIL)."""

from __future__ import annotations

import argparse

from plant_sim.commands import add_model_commands, run_cli
from plant_sim.sil.serve_cmd import add_serve_command

__all__ = ["parser", "main"]


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="plant-sim", description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)
    add_model_commands(sub)
    add_serve_command(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    return run_cli(parser(), argv)


if __name__ == "__main__":
    raise SystemExit(main())
