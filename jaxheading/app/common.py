"""Pieces the command groups share: argument types, the tunnel and weights flags."""

from __future__ import annotations

import argparse
import math

from jaxheading.runtime import schema

__all__ = ["positive", "count", "frame_size", "add_tunnel", "parse_tunnel", "add_weights",
           "check_weights_flag"]


def positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


def count(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {text}")
    return value


def frame_size(text: str) -> tuple[int, int]:
    """WxH, such as 640x480, at least 16x16."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH such as 640x480, got {text!r}") from None
    if w < 16 or h < 16:
        raise argparse.ArgumentTypeError(f"frames must be at least 16x16, got {text}")
    return w, h


def add_weights(parser) -> None:
    learned = [m for m, spec in schema.METHODS.items() if spec.weights]
    parser.add_argument("--weights", "--bundle", dest="weights", metavar="W",
                        help=f"method {', '.join(learned)}: a bundle, a train-cnn folder or "
                             f"a weights .npz")


def check_weights_flag(method: str, weights) -> None:
    """ValueError unless --weights is given exactly for the learned methods."""
    if bool(schema.method(method).weights) != bool(weights):
        raise ValueError(f"method {method} needs --weights (a bundle, a train-cnn folder or a "
                         f".npz)" if not weights else
                         f"--weights applies to a learned method, not {method}")


def add_tunnel(parser, positional=False):
    names = ["tunnel"] if positional else ["--tunnel"]
    kwargs = {} if positional else {"default": "mjolkudd"}
    parser.add_argument(*names, metavar="T", **kwargs,
                        help="preset (mjolkudd, mine790, straight), random:SEED, or a "
                             "JSON file of generator parameters (see README)")


def parse_tunnel(parser, args):
    """Turn args.tunnel into a TunnelSpec (keeping the text); a bad one is a usage error."""
    from jaxheading.sim.tunnel import parse_tunnel

    args.tunnel_text = args.tunnel
    try:
        args.tunnel = parse_tunnel(args.tunnel)
    except ValueError as err:
        parser.error(f"argument --tunnel: {err}")
