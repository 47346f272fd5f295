"""The `jaxheading` command line.

    jaxheading estimate {lidar,depth,contour,cnn} INPUT... [--json] [--overlay DIR]
                        [--SETTING VALUE ...] [--weights W]
    jaxheading demo [--yaw DEG] [--offset M] [--out DIR]
    jaxheading fly --tunnel T --method M --drones N [--SETTING VALUE ...] [--seed S]
                   [--duration S] [--json] [--out DIR] [--video FILE.mp4]
    jaxheading tunnel T [--xml FILE]
    jaxheading sweep [--tunnel T] [--method M] [--cells 8x8] [--episodes R] [--out DIR] ...
                     [--coordinator HOST:PORT --num-processes P --process-id I | --distributed]
    jaxheading tune [--search {cmaes,grad}] [--tunnel T] [--method M] [--budget N] ...
    jaxheading train-cnn [--epochs E --steps S --batch B --tunnels N --out DIR] [--paper]
    jaxheading export --method M [--SETTING VALUE ...] [--set KEY=VALUE]...
                      [--weights W.npz | --bundle B] --out DIR
    jaxheading replay BAG --bundle B [--scan-topic /scan] [--image-topic TOPIC]
                      [--clockwise] --out DIR
    jaxheading paper [--out DIR] [--full] [--methods M,M] [--weights CNN] [--drones N]
                     [--duration S] [--camera WxH]

The estimator flags (--theta-geom, --beta, --median-window, --contour-mode, ...) are
generated from the settings schema (`jaxheading.app.flags`). The top floor: it may import
every layer; nothing imports it. JAX loads only inside the commands, so `jaxheading --help`
is instant.
"""

from __future__ import annotations

import argparse
import sys

from jaxheading.app import bundles, estimate, experiments, flight, paper
from jaxheading.app.common import USAGE, CliError, Parser, parse_tunnel
from jaxheading.memory import MemoryLimitError


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="jaxheading", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for group in (estimate, flight, experiments, bundles, paper):
        group.add_parsers(sub)
    return parser


def main(argv=None) -> int:
    """Run one command; every failure is one line on stderr (README, "Failure behaviour")."""
    args = build_parser().parse_args(argv)  # a usage error exits 2 here, in one line
    try:
        if getattr(args, "tunnel_arg", False):
            parse_tunnel(args)
        return args.func(args)
    except CliError as err:
        return err.report()
    except MemoryLimitError as err:  # checked once compiled, before the batch allocates
        return CliError(args.command, f"{err}; ask for fewer", USAGE).report()
    except KeyboardInterrupt:
        return CliError(args.command, "interrupted", 130).report()
    except Exception as err:  # the allocator's own word, past the memory check's estimate
        if "RESOURCE_EXHAUSTED" not in str(err)[:300]:
            raise
        return CliError(args.command, "out of memory while running; ask for fewer drones, "
                        "episodes or a smaller chunk", USAGE).report()


if __name__ == "__main__":
    sys.exit(main())
