"""``semslam config``: show the effective configuration."""

from __future__ import annotations

import argparse
import sys

from semslam.config import dump_config, load_config

NAME = "config"
HELP = "print the effective configuration as TOML"
DESCRIPTION = """Print the effective configuration (defaults overridden by --config FILE) as TOML.

The output loads back unchanged, so a good start for your own file is:
  semslam config --dump > my.toml
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--dump", action="store_true", help="print the configuration (the default action)"
    )


def run(args: argparse.Namespace) -> int:
    sys.stdout.write(dump_config(load_config(args.config)))
    return 0
