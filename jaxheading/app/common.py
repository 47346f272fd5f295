"""Pieces the command groups share: the one-line error, argument types, the tunnel and
weights flags, and the checks of output paths."""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

from jaxheading.runtime import jsonio, schema
from jaxheading.runtime.bundle import MANIFEST, bundle_target_problem
from jaxheading.train.files import REPORTS

__all__ = ["USAGE", "DATA", "CliError", "Parser", "positive", "count", "at_most", "seed",
           "duration", "output_dir", "output_file", "check_output", "check_report_out",
           "report_dir", "report_command", "keep_inputs", "REPORTS", "add_tunnel",
           "parse_tunnel", "add_weights", "check_weights_flag", "load_cnn", "frame_size",
           "RENDER_MAX"]

USAGE, DATA = 2, 1  # exit codes: the command line (or a settings file) is wrong; a data file is


class CliError(Exception):
    """A failure told in one line on stderr, `jaxheading: WHERE: WHAT`, and an exit code.

    WHERE is the file, flag or command at fault (None: WHAT names it itself).
    """

    def __init__(self, where, what, code: int = USAGE):
        super().__init__(f"{where}: {what}" if where else str(what))
        self.code = code

    def report(self) -> int:
        print(f"jaxheading: {' '.join(str(self).splitlines())}"[:1000], file=sys.stderr)
        return self.code


class Parser(argparse.ArgumentParser):
    """argparse whose usage errors are one line (`jaxheading: --flag: problem (see ...)`)."""

    def error(self, message):
        where, sep, what = message.partition(": ")
        if where.startswith("argument ") and sep:
            where = where[len("argument "):]
        else:
            where, what = self.prog.partition(" ")[2] or "command line", message
        CliError(where, f"{what} (see {self.prog} --help)").report()
        sys.exit(USAGE)


def positive(text: str) -> float:
    try:
        value = jsonio.number(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


def duration(text: str) -> float:
    """Seconds of flight, in (0, RUN_LIMITS['duration']]."""
    value, limit = positive(text), schema.RUN_LIMITS["duration"]
    if value > limit:
        raise argparse.ArgumentTypeError(f"must be at most {limit:g} s, got {text}")
    return value


def count(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {text}")
    return value


def at_most(most: int, least: int = 1):
    """An argparse type: an integer in [least, most]."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if not least <= value <= most:
            raise argparse.ArgumentTypeError(f"must be an integer in [{least}, {most}], got "
                                             f"{text}")
        return value

    parse.__name__ = "integer"
    return parse


seed = at_most(schema.RUN_LIMITS["seed"], least=0)


def check_output(path, folder: bool = True) -> str | None:
    """Why `path` cannot be written (a folder, or a file when `folder` is False), or None.

    Nothing is created: the nearest existing ancestor must be a writable folder. An empty
    path is refused: it would write into the current folder.
    """
    if not str(path).strip():
        return "an empty path; give a folder or file name"
    path = Path(path)
    if path.is_symlink() and not path.exists():  # mkdir of it raised FileExistsError
        return f"{path} is a link to {os.readlink(path)}, which does not exist"
    if folder and path.exists() and not path.is_dir():
        return f"{path} is an existing file; give a folder (new or existing)"
    if not folder and path.is_dir():
        return f"{path} is a folder; give a file name"
    if path.exists():
        return None if os.access(path, os.W_OK) else f"{path} is not writable"
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        return f"{parent} is a file, so {path} cannot be created"
    if not os.access(parent, os.W_OK | os.X_OK):
        return f"cannot create {path}: {parent} is not writable"
    return None


# the runs a resume continues or a re-run replaces: no other command writes into them
RUNS = ("sweep", "tune", "train-cnn")
_MARKS = {"sweep.json": "sweep", "settings.json": "train-cnn", "evaluation.json": "evaluate",
          "paper.json": "paper"}


def report_command(folder) -> str | None:
    """The report command whose run `folder` holds, or None: the `command` its config.json
    or summary.json records (sweep and tune), else a file only one command writes."""
    from jaxheading.runtime import jsonio

    folder = Path(folder)
    for name in ("config.json", "summary.json"):
        try:
            command = jsonio.loads((folder / name).read_text()).get("command")
        except (OSError, UnicodeDecodeError, ValueError, AttributeError):
            continue
        if command in REPORTS:
            return command
    return next((command for mark, command in _MARKS.items() if (folder / mark).exists()),
                None)


def check_report_out(path, command: str, inputs: dict | None = None) -> str | None:
    """Why `path` cannot be `command`'s report folder, or None: `check_output`'s reasons,
    a folder holding another command's run, an entry of the wrong kind where the report
    writes a file or a folder, or one that is (or holds) one of `inputs`, the files the
    command reads ({what: path}: `keep_inputs`). Nothing is created."""
    problem = check_output(path)
    path = Path(path)
    if problem or not path.is_dir():
        return problem
    if (path / MANIFEST).is_file():  # the report's files would go in among its weights
        return f"{path} is a bundle; give another folder for the {command}'s report"
    theirs = report_command(path)
    if theirs not in (None, command):
        return f"{path} holds {theirs}'s report; give another folder for the {command}"
    entries = []
    for name in REPORTS[command]:
        found = sorted(path.glob(name)) if "*" in name else [path / name.rstrip("/")]
        for entry in found:
            if name.endswith("/") and entry.exists() and not entry.is_dir():
                return f"{entry} is a file where {command} writes a folder; give another --out"
            if name == "bundle/" and (refusal := bundle_target_problem(entry)):
                return f"{refusal}; give another --out"
            if not name.endswith("/") and entry.is_dir():
                return f"{entry} is a folder where {command} writes a file; give another --out"
        entries += found
    if inputs:
        from jaxheading.io import overwritten_input

        problem = overwritten_input(entries, inputs)
        return problem and f"{problem}; give another --out"
    return None


def keep_inputs(where: str, outputs, inputs: dict) -> None:
    """A usage error (CliError) at `where` if writing `outputs` would replace one of
    `inputs` ({what: path}): no output of a command may be one of its input files, nor a
    folder holding one (`jaxheading.io.overwritten_input`)."""
    from jaxheading.io import overwritten_input

    problem = overwritten_input(outputs, inputs)
    if problem:
        raise CliError(where, f"{problem}; give another {where}")


def _output_type(folder: bool):
    def parse(text: str) -> str:
        problem = check_output(text, folder)
        theirs = report_command(text) if folder and not problem else None
        if theirs in RUNS:
            problem = f"{text} holds {theirs}'s report; give another folder"
        if problem:
            raise argparse.ArgumentTypeError(problem)
        return text

    parse.__name__ = "folder" if folder else "file"
    return parse


# a folder for plain outputs: new, or existing but not a sweep's, tune's or train-cnn's run
output_dir, output_file = _output_type(True), _output_type(False)


def report_dir(command: str):
    """An argparse type: a folder `check_report_out(path, command)` accepts."""

    def parse(text: str) -> str:
        problem = check_report_out(text, command)
        if problem:
            raise argparse.ArgumentTypeError(problem)
        return text

    parse.__name__ = "folder"
    return parse


RENDER_MAX = 1280  # px a side: twice the paper's 640x480; the CNN sees 128x128 after resizing


def frame_size(text: str) -> tuple[int, int]:
    """WxH, such as 640x480, 16 to RENDER_MAX px a side."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH such as 640x480, got {text!r}") from None
    if not (16 <= w <= RENDER_MAX and 16 <= h <= RENDER_MAX):
        raise argparse.ArgumentTypeError(f"frames must be 16 to {RENDER_MAX} px a side, got "
                                         f"{text}")
    return w, h


def add_weights(parser) -> None:
    learned = [m for m, spec in schema.METHODS.items() if spec.weights]
    parser.add_argument("--weights", dest="weights", metavar="W",
                        help=f"method {', '.join(learned)}: a bundle, a train-cnn folder or "
                             f"a weights .npz")


def check_weights_flag(method: str, weights) -> None:
    """ValueError unless --weights is given exactly for the learned methods."""
    if bool(schema.method(method).weights) != bool(weights):
        raise ValueError(f"method {method} needs --weights (a bundle, a train-cnn folder or a "
                         f".npz)" if not weights else
                         f"--weights applies to a learned method, not {method}")


def load_cnn(weights, settings: dict):
    """The network of --weights, with `settings["size"]` set to its input side. A bare
    .npz is read at the --size given (its shapes fix the rest); a --size that differs from
    the network's is a ValueError, never dropped. A file at fault is a CliError (DATA)."""
    from jaxheading.cnn import INPUT_SIZE, load_model

    size = settings.get("size")
    try:
        model = load_model(weights, INPUT_SIZE if size is None else size)
    except ValueError as err:  # BundleError too: the file is at fault, not the flags
        raise CliError(None, err, DATA) from None  # names the file
    if size is not None and size != model.arch.size:
        raise ValueError(f"--size {size}, but {weights} is a network of {model.arch.size} px "
                         f"inputs")
    settings["size"] = model.arch.size
    return model


def add_tunnel(parser, positional=False):
    names = ["tunnel"] if positional else ["--tunnel"]
    kwargs = {} if positional else {"default": "mjolkudd"}
    parser.add_argument(*names, metavar="T", **kwargs,
                        help="preset (mjolkudd, mine790, straight), random:SEED, a family "
                             "member FAMILY:SEED (e.g. mixed:1000003, or FILE.json:SEED for "
                             "a family file), or a JSON file of generator parameters (see "
                             "README)")


def parse_tunnel(args):
    """Turn args.tunnel into a TunnelSpec (keeping the text) and args.tunnel_sensors (the
    sensor nuisances of a family member FAMILY:SEED, else {}); a bad one is a usage error."""
    from jaxheading.sim.families import parse_member
    from jaxheading.sim.tunnel import parse_tunnel

    args.tunnel_text, args.tunnel_sensors = args.tunnel, {}
    try:
        member = parse_member(args.tunnel)
        if member is not None:
            args.tunnel, args.tunnel_sensors = member.spec, member.sensors
        else:
            args.tunnel = parse_tunnel(args.tunnel)
    except ValueError as err:
        raise CliError("--tunnel", err) from None
