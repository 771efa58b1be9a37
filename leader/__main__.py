"""``python -m leader``: the leader role's command line (leader/main.py has the behaviour)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from common.roles import add_common_arguments, run_role, scenario_from_args
from leader.main import LeaderConfig, main


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m leader",
        description="The operator station: answers every world tick with the scenario's "
        "operator command (scripted mission or recorded trace). Prints READY once its bus is "
        "open.",
    )
    add_common_arguments(parser)
    return parser


def cli(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    config = LeaderConfig(scenario=scenario_from_args(parser, args), run=args.run)

    def body(bus, ready, stop) -> int:
        result = main(config, bus, ready=ready, stop=stop)
        return 0 if result.completed or stop.is_set() else 1

    return run_role("leader", args.log_level, args.connect, body)


if __name__ == "__main__":
    sys.exit(cli())
