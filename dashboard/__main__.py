"""``python -m dashboard CONFIG [--set k=v ...]``: serve the trial dashboard.

Started by ``prosthesis run`` beside the control process (same config and
overrides) or by ``prosthesis dashboard`` to attach to a running trial. Serves
until SIGTERM or SIGINT; waits for the loop if it is not up yet.
"""

from __future__ import annotations

import argparse
import logging
import sys

from dashboard.app import serve
from framework.config import ConfigError
from framework.config.loader import load_config


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m dashboard", description=__doc__.splitlines()[0])
    parser.add_argument("config", help="run config YAML (the trial's)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="K=V",
                        help="override a config value (dotted.path=value), repeatable")
    parser.add_argument("--log-level", default="INFO")
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(),
                        format="%(asctime)s dashboard %(levelname)s %(name)s: %(message)s")
    try:
        config = load_config(args.config, args.overrides)
    except ConfigError as exc:
        sys.stderr.write(f"{exc}\n")
        return 2
    serve(config)
    return 0


if __name__ == "__main__":
    sys.exit(main())
