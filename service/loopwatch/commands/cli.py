"""The ``loopwatch`` command: one sub-command per module, each with ``add_arguments`` and ``run``.

Every option that a deployment would set also reads an environment variable (shown in
``--help``), so that a systemd unit or a container can configure it without a command line.
"""

from __future__ import annotations

import argparse
import importlib
import sys

#: sub-command -> (module, one-line help)
COMMANDS = {
    "paper": (
        "loopwatch.commands.paper",
        "reproduce Section 5 of the paper on its simulated DC motor-generator",
    ),
    "analyze": (
        "loopwatch.commands.analyze",
        "replay a recorded CSV (t,u,y) through a loop's detector",
    ),
    "serve": ("loopwatch.commands.serve", "run the monitoring daemon over Zenoh"),
    "demo": (
        "loopwatch.commands.demo",
        "run daemon, simulated plant and alarm watcher on an embedded router",
    ),
    "assess": (
        "loopwatch.commands.assess",
        "assess a recorded CSV (t,u,y): oscillation, stiction, Harris index",
    ),
    "web": (
        "loopwatch.commands.web",
        "serve the operator's pages and Prometheus metrics over HTTP",
    ),
    "router": (
        "loopwatch.commands.router",
        "run an embedded Zenoh router (for sites without zenohd)",
    ),
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = argparse.ArgumentParser(prog="loopwatch", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(
            name,
            help=help_text,
            description=help_text,
            formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        )
        p.set_defaults(_module=module)
        # only the chosen command's module is imported, so that `loopwatch paper` does not load
        # zenoh and a broken optional dependency of one command cannot break the others
        if argv[:1] == [name]:
            importlib.import_module(module).add_arguments(p)
    args = parser.parse_args(argv)
    return int(importlib.import_module(args._module).run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
