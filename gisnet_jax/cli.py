"""Shared plumbing of the run scripts: one-line errors, no tracebacks, and the flags of the configuration."""

from __future__ import annotations

import argparse
import os
import shlex
import sys

from gisnet_jax import interrupts
from gisnet_jax.errors import GisnetError
from gisnet_jax.memory import keep_freed_memory

__all__ = ["run_cli", "add_config_flags", "config_from_args", "given_fields", "full_help", "on_off"]


def run_cli(main, argv=None) -> int:
    """Runs `main(argv)`; library errors print one line and exit 2, Ctrl-C exits 130 with
    what it saved and the command that resumes. Freed memory stays in the process
    (`gisnet_jax.memory`)."""
    interrupts.install()
    keep_freed_memory()
    try:
        main(argv)
    except GisnetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:
        args = sys.argv[1:] if argv is None else list(argv)
        cmd = " ".join(shlex.quote(x) for x in ["python", "-m", _module_name(), *args])
        print(interrupted_message(e, cmd), file=sys.stderr)
        # Leave at once: a normal interpreter shutdown while XLA is still compiling on its own
        # threads crashed (exit 139). Checkpoint writes were already waited for by the loop.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(130)
    return 0


def interrupted_message(e: KeyboardInterrupt, cmd: str) -> str:
    """What a Ctrl-C left, in one line: the step saved and the command that resumes from it."""
    if not isinstance(e, interrupts.Interrupted):
        return f"interrupted; the same command starts again, reusing what was finished: {cmd}"
    if e.saved_step is not None:
        return f"interrupted: step {e.saved_step} is saved in {e.workdir}; the same command resumes from it: {cmd}"
    made = f" ({e.workdir} removed)" if e.removed else ""
    return f"interrupted before the first checkpoint: nothing saved{made}; the same command starts again: {cmd}"


def _module_name() -> str:
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    return spec.name if spec is not None else sys.argv[0]


# -- the configuration's flags ---------------------------------------------------------------------

def add_config_flags(p: argparse.ArgumentParser, exclude=(), sections=None, preset: bool = True) -> None:
    """--preset, every config field's dotted flag (``--model.gcn_norm``) and the short flags of
    the fields that have one, all made from `gisnet_jax.config`'s fields, and --help-all.
    `exclude`: dotted names the script sets itself; `sections`: only those sections' fields
    (default all). --help shows the short flags, grouped by section; --help-all every flag
    (the reference of docs/cli.md)."""
    from gisnet_jax.config import SECTIONS, fields_of
    from gisnet_jax.configs import PRESETS

    p.add_argument("--help-all", action=_HelpAll, nargs=0, help="every flag, with its default, and exit")
    if preset:
        p.add_argument("--preset", default="default", choices=PRESETS,
                       help=f"{', '.join(PRESETS)}: gisnet_jax/configs/NAME.py (default: default)")
    sections = tuple(sections or SECTIONS)
    groups = {s: p.add_argument_group(f"{s} (--{s}.FIELD for every field; all in docs/cli.md or --help-all)")
              for s in sections}
    for section, f in fields_of():
        key = f"{section}.{f.name}"
        if key in exclude or section not in sections:
            continue
        kw = _flag_kwargs(section, f)
        short = f.metadata.get("flag")
        dotted = groups[section].add_argument(f"--{key}", dest=key, default=argparse.SUPPRESS,
                                              **{**kw, "help": argparse.SUPPRESS})
        if short:  # both set the field; --help-all lists the dotted name on the short flag's line
            twin = groups[section].add_argument(short, dest=key, default=argparse.SUPPRESS, **kw)
            twin.full_help = f"(= --{key}) {kw['help']}"
        else:
            dotted.full_help = kw["help"]


class _HelpAll(argparse.Action):
    """--help-all: the help with every config field's flag."""

    def __call__(self, parser, namespace, values, option_string=None):
        print(full_help(parser), end="")
        parser.exit()


def full_help(parser: argparse.ArgumentParser) -> str:
    """The parser's help with every config field's flag shown."""
    for action in parser._actions:
        if hasattr(action, "full_help"):
            action.help = action.full_help
    return parser.format_help()


def _flag_kwargs(section: str, f) -> dict:
    from gisnet_jax.config import field_type

    kind, meta = field_type(section, f), f.metadata
    optional = f.default is None or "None" in str(f.type)
    default = "none" if f.default is None else ("on" if f.default is True else "off" if f.default is False
                                                else " ".join(map(str, f.default)) if isinstance(f.default, tuple)
                                                else f"{f.default:g}" if isinstance(f.default, float) else f.default)
    kw = dict(help=f"{meta['help']} (default {default})")
    if kind is bool:
        kw.update(type=on_off, metavar="on|off")
    elif kind is tuple:
        kw.update(type=float, nargs=len(f.default), metavar=meta.get("metavar") or "X")
    else:
        convert = {int: int, float: float}.get(kind, str)
        kw.update(type=_or_none(convert) if optional else convert)
        if meta.get("choices"):
            kw["choices"] = meta["choices"]
        kw["metavar"] = meta.get("metavar") or ("{" + ",".join(meta["choices"]) + "}" if meta.get("choices")
                                                else kind.__name__.upper())
    return kw


def _or_none(convert):
    def parse(s: str):
        return None if s.strip().lower() == "none" else convert(s)

    parse.__name__ = convert.__name__
    return parse


def on_off(s: str) -> bool:
    v = s.strip().lower()
    if v in ("1", "true", "on", "yes"):
        return True
    if v in ("0", "false", "off", "no"):
        return False
    raise argparse.ArgumentTypeError(f"expected on/off, got {s!r}")


def given_fields(a: argparse.Namespace) -> dict:
    """The dotted config fields that the command line gave (--epochs alone also sets
    --max-steps none: the epochs then set the budget)."""
    from gisnet_jax.config import SECTIONS

    given = {k: tuple(v) if isinstance(v, list) else v for k, v in vars(a).items()
             if "." in k and k.split(".", 1)[0] in SECTIONS}
    if "train.epochs" in given and "train.max_steps" not in given:
        given["train.max_steps"] = None
    return given


def config_from_args(a: argparse.Namespace, **fixed):
    """The run's Config: --preset, then --model's architecture, then every flag given, then `fixed`."""
    from gisnet_jax.config import resolve

    given = {**given_fields(a), **fixed}
    return resolve(a.preset, given.pop("model.name", "gisnet"), given)
