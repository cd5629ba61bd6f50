"""`planner-service` command line: serve | plan | strip | import-wan | make-demo | inspect | bench | check-equivalence.

Each subcommand parses its flags here and calls into the module that owns the work; heavy imports happen
inside the handlers so `planner-service --help` stays fast.
"""

from __future__ import annotations

import argparse
import json
import sys


def _check_equivalence(args: argparse.Namespace) -> int:
    from planner_service.model.sv_wam import check_equivalence

    report = check_equivalence(args.preset, seed=args.seed)
    print(json.dumps(report))
    return 0 if report["ok"] else 1


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="planner-service", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("check-equivalence", help="prove the cached action path equals the masked joint forward")
    p.add_argument("--preset", default="tiny")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(handler=_check_equivalence)

    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.handler(args)


if __name__ == "__main__":
    sys.exit(main())
