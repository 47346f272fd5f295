"""Command-line flags for the estimator settings, generated from the settings schema.

Every setting of every method gets one flag (`--theta-geom`, `--beta`, `--contour-mode`,
...), parsed and checked by the schema, with the schema's doc, unit and per-method default
in its help. A flag the chosen method does not have is a usage error naming the methods
that do.
"""

from __future__ import annotations

import argparse

from jaxheading.runtime import jsonio, schema

__all__ = ["add_setting_flags", "settings_from_flags", "setting_type"]


def setting_type(setting: schema.Setting):
    """An argparse `type` that reads a value (JSON, or a bare word) and checks it."""

    def parse(text: str):
        try:
            value = jsonio.loads(text)
        except ValueError:  # not JSON, or not strict JSON (NaN, a duplicate key, too deep)
            value = text  # a bare word such as paper, or lo,hi for a sector
            try:
                value = jsonio.number(text)  # inf and nan, which JSON lacks, refused as such
            except ValueError:
                pass
            if "," in text:
                try:
                    value = [jsonio.number(v) for v in text.split(",")]
                except ValueError:
                    pass
        try:
            return setting.check(value)
        except schema.SettingError as bad:
            raise argparse.ArgumentTypeError(f"must be {bad}, got {text}") from None

    parse.__name__ = setting.name  # argparse names the type in its messages
    return parse


def _settings_by_name(gains: bool) -> dict[str, list[tuple[str, schema.Setting]]]:
    out: dict[str, list] = {}
    for name, spec in schema.METHODS.items():
        for s in spec.settings:
            if gains or not s.gain:
                out.setdefault(s.name, []).append((name, s))
    return out


def add_setting_flags(parser, gains: bool = True, title: str = "estimator settings"):
    """One flag per setting (default None: the method's own default applies).

    `gains=False` leaves out the gains, for the tuners that search them.
    """
    group = parser.add_argument_group(title, "defaults are the paper's (per method)")
    for name, owners in _settings_by_name(gains).items():
        setting = owners[0][1]
        defaults = ", ".join(f"{m} {s.default!r}" for m, s in owners)
        unit = f" [{setting.unit}]" if setting.unit else ""
        flags = [setting.cli_flag]
        if setting.flag:  # --contour-mode is also --mode
            flags.append("--" + name.replace("_", "-"))
        group.add_argument(*flags, dest=f"setting_{name}", type=setting_type(setting),
                           metavar=name.upper(), default=None,
                           help=f"{setting.doc}{unit} (default: {defaults})")


def settings_from_flags(args, method: str) -> dict:
    """{setting: value} of the flags given for `method`; ValueError for a flag it lacks."""
    spec = schema.method(method)
    given = {k[len("setting_"):]: v for k, v in vars(args).items()
             if k.startswith("setting_") and v is not None}
    own = {s.name for s in spec.settings}
    for name in given:
        if name not in own:
            owners = [m for m, sp in schema.METHODS.items()
                      if name in {s.name for s in sp.settings}]
            flag = schema.METHODS[owners[0]].setting(name).cli_flag
            raise ValueError(f"{flag} applies to method {' and '.join(owners)} only, not "
                             f"{method}")
    return given
