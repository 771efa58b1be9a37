"""``python -m platoon.world``: the world role's command line (world/main.py has the behaviour)."""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from platoon.common.command_line import (
    add_common_arguments,
    add_faults_argument,
    exit_process,
    faults_from_args,
    number_arg,
    pace_arg,
    run_role,
    scenario_from_args,
)
from platoon.world.main import WorldConfig, main


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m platoon.world",
        description="The world: integrates every airframe and the wind in lockstep with the "
        "agents (publishes the tick-k states, waits for the tick-k commands, steps). Prints "
        "READY once its bus is open, then waits for every agent and the leader.",
    )
    add_common_arguments(parser)
    parser.add_argument(
        "--pace",
        type=pace_arg,
        default=None,
        metavar="max|realtime|Nx",
        help="max (as fast as possible, the default), realtime, or a factor of it such as 2x",
    )
    parser.add_argument(
        "--deadline-ms",
        type=number_arg(zero=False),
        default=None,
        metavar="MS",
        help="a hard per-tick command deadline (implies --hard-deadline; tick 0, the start, "
        "at least 2000); a late command is replaced by the UAV's last one",
    )
    parser.add_argument(
        "--hard-deadline",
        action="store_true",
        help="hold every command that misses its tick's deadline (2000 ms at pace max, dt/factor "
        "otherwise), as an experiment on deadlines wants. Default: elastic, the world waits for "
        "every live agent's command (the simulated clock falls behind the pace) and holds only "
        "those of agents gone or stalled past --stall-ms",
    )
    parser.add_argument(
        "--stall-ms",
        type=number_arg(zero=False),
        default=None,
        metavar="MS",
        help="elastic runs: a live agent from which nothing came for this long while the world "
        "waits is stalled, and its commands are held until it catches up (default 1000 at a "
        "paced run, 2000 at pace max)",
    )
    parser.add_argument(
        "--start-timeout",
        type=number_arg(zero=False),
        default=30.0,
        metavar="S",
        help="seconds to wait for every agent's and the leader's liveliness token (default 30)",
    )
    add_faults_argument(parser)
    return parser


def cli(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    scenario = scenario_from_args(parser, args)
    config = WorldConfig(
        scenario=scenario,
        run=args.run,
        pace=args.pace,
        deadline_s=None if args.deadline_ms is None else args.deadline_ms / 1e3,
        start_timeout_s=args.start_timeout,
        faults=faults_from_args(parser, args, scenario),
        hard_deadline=args.hard_deadline,
        stall_s=None if args.stall_ms is None else args.stall_ms / 1e3,
    )

    def body(bus, ready, stop) -> int:
        result = main(config, bus, ready=ready, stop=stop)
        return 0 if result.completed or result.ended_by or stop.is_set() else 1

    # at pace max its 26 puts a tick go out in fewer batches (common.zenoh_bus, lower_tx_priority);
    # at a paced run their latency counts against the agents' deadline
    return run_role(
        "world",
        args.log_level,
        args.connect,
        body,
        lower_tx=config.pace is None,
        credentials=args.credentials,
    )


if __name__ == "__main__":
    exit_process(cli())
