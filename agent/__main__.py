"""``python -m platoon.agent``: the agent role's command line (agent/main.py has the behaviour)."""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from platoon.agent.core import agent_params
from platoon.agent.main import AgentConfig, lowers_tx_priority, main
from platoon.common.command_line import (
    add_common_arguments,
    add_faults_argument,
    exit_process,
    faults_from_args,
    index_arg,
    number_arg,
    pace_arg,
    run_role,
    scenario_from_args,
)
from platoon.common.roles import DIVERGED_EXIT


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m platoon.agent",
        description="Agent J: VNF N_J and UAV J's local controller. Reads only its airframe's "
        "state and its predecessor's VNF (agent 1: the leader's command); writes only its VNF "
        "and its airframe command. Prints READY once its bus is open.",
    )
    add_common_arguments(parser)
    parser.add_argument(
        "--id", type=index_arg, required=True, metavar="J", help="UAV index, 1 = head"
    )
    parser.add_argument(
        "--rejoin",
        action="store_true",
        help="restart after a crash: start from the current tick, continuing the VNF from its "
        "last message in the run's last-value cache (else from the UAV's measured state)",
    )
    parser.add_argument(
        "--rejoin-max-age",
        type=number_arg(zero=True),
        default=5.0,
        metavar="S",
        help="oldest cached VnfMsg a rejoin continues from, in simulated seconds (default 5)",
    )
    add_faults_argument(parser)
    parser.add_argument(
        "--pace",
        type=pace_arg,
        default=None,
        metavar="max|realtime|Nx",
        help="the world's pace (default max); only sets the default --input-deadline-ms",
    )
    parser.add_argument(
        "--input-deadline-ms",
        type=number_arg(zero=False),
        default=None,
        metavar="MS",
        help="how long a missing predecessor input is waited for after the world's tick has "
        "started before the agent proceeds with what it holds (default 2 dt/factor at a paced "
        "run, 1000 at pace max; platoon run passes the world's stall bound unless it has a hard "
        "deadline)",
    )
    return parser


def cli(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    scenario = scenario_from_args(parser, args)
    if args.id > scenario.n_uavs:
        parser.error(f"--id: {args.id} is not a UAV of this scenario (n_uavs = {scenario.n_uavs})")
    config = AgentConfig(
        scenario=scenario,
        run=args.run,
        j=args.id,
        rejoin=args.rejoin,
        rejoin_max_age_s=args.rejoin_max_age,
        faults=faults_from_args(parser, args, scenario),
        pace=args.pace,
        input_deadline_s=None if args.input_deadline_ms is None else args.input_deadline_ms / 1e3,
    )

    def body(bus, ready, stop) -> int:
        result = main(config, bus, ready=ready, stop=stop)
        if result.diverged is not None and not stop.is_set():
            return DIVERGED_EXIT
        return 0 if result.completed or stop.is_set() else 1

    params = agent_params(scenario, args.id, config.faults)
    lower_tx = lowers_tx_priority(params, config.pace)
    return run_role(
        f"agent/{args.id}",
        args.log_level,
        args.connect,
        body,
        lower_tx=lower_tx,
        credentials=args.credentials,
    )


if __name__ == "__main__":
    exit_process(cli())
