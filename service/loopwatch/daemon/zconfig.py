"""Zenoh configuration from the command line, in one place for the daemon and every client.

``--mode``, ``--connect``, ``--listen`` and ``--zenoh-config`` each fall back to an environment
variable (``LOOPWATCH_ZENOH_MODE``, ``LOOPWATCH_ZENOH_CONNECT``, ``LOOPWATCH_ZENOH_LISTEN``, comma
separated, and ``LOOPWATCH_ZENOH_CONFIG``). Multicast scouting is off unless a config file turns
it on: a plant network says where its routers are.
"""

from __future__ import annotations

import argparse
import json
import os

import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def _env_list(name: str) -> list[str]:
    return [e.strip() for e in os.environ.get(name, "").split(",") if e.strip()]


def add_zenoh_arguments(parser: argparse.ArgumentParser, *, default_mode: str = "client") -> None:
    g = parser.add_argument_group("zenoh")
    g.add_argument("--mode", choices=("router", "peer", "client"), default=os.environ.get("LOOPWATCH_ZENOH_MODE"),
                   help=f"zenoh session mode; default: the --zenoh-config file's mode, else {default_mode} "
                        "[env LOOPWATCH_ZENOH_MODE]")
    parser.set_defaults(zenoh_default_mode=default_mode)
    g.add_argument("--connect", "-e", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint to connect to, repeatable [env LOOPWATCH_ZENOH_CONNECT]")
    g.add_argument("--listen", "-l", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint to listen on, repeatable [env LOOPWATCH_ZENOH_LISTEN]")
    g.add_argument("--zenoh-config", "-c", default=os.environ.get("LOOPWATCH_ZENOH_CONFIG"), metavar="FILE",
                   help="zenoh JSON5 configuration file, applied first [env LOOPWATCH_ZENOH_CONFIG]")


def make_config(args: argparse.Namespace, *, default_connect: bool = True) -> zenoh.Config:
    """A zenoh Config from the parsed arguments.

    A client with no ``--connect`` connects to :data:`DEFAULT_ENDPOINT`, where ``loopwatch serve``
    listens by default.
    """
    conf = zenoh.Config.from_file(args.zenoh_config) if args.zenoh_config else zenoh.Config()
    if args.mode is None and not args.zenoh_config:
        args.mode = getattr(args, "zenoh_default_mode", None) or "client"
    if args.mode is not None:   # else the file's own mode stands
        conf.insert_json5("mode", json.dumps(args.mode))
    connect = args.connect if args.connect is not None else _env_list("LOOPWATCH_ZENOH_CONNECT")
    listen = args.listen if args.listen is not None else _env_list("LOOPWATCH_ZENOH_LISTEN")
    if not connect and args.mode == "client" and default_connect and not args.zenoh_config:
        connect = [DEFAULT_ENDPOINT]
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if not args.zenoh_config:
        conf.insert_json5("scouting/multicast/enabled", "false")
    return conf
