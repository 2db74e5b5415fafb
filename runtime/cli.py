"""``guidewalk-run``: the GuideWalk runtime (on the robot, or ``--sim`` against the MuJoCo emulator).

The command line (``runtime.arguments``), then one run (``runtime.run``). Exit status: 0 for a goal
reached, ``--duration``, SIGINT/SIGTERM; 1 for a run that ended in a fault; 2 for a run refused before
it armed: arguments or a config (before anything opens), a port in use, a driver that did not start,
a failed preflight or a hardware node that never reported ready.
"""
from __future__ import annotations

import asyncio
import logging
import sys

from runtime.arguments import checked_config, parse_args, service_unit


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        cfg = checked_config(args)
    except ValueError as e:
        print(f"guidewalk-run: {e}", file=sys.stderr)
        return 2
    if args.print_service:
        print(service_unit(args, cfg))
        return 0
    sys.setswitchinterval(cfg.gil_switch_interval_ms / 1e3)  # RuntimeConfig.gil_switch_interval_ms: why
    from runtime.run import Run

    try:
        return asyncio.run(Run(args, cfg).main())
    except SystemExit as e:
        if isinstance(e.code, str):
            print(e.code, file=sys.stderr)
            return 2
        raise


if __name__ == "__main__":
    sys.exit(main())
