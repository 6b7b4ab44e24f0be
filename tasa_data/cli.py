"""Shared command-line plumbing: draccus parsing as lerobot does it, subcommands, and one-line errors.

Every tasa-* command parses a config dataclass with draccus (`--a.b=value`, `--config_path=file.yaml`),
accepts `--log-level` (or `--log_level`), and exits non-zero with a one-line reason on bad input.
"""

from __future__ import annotations

import errno
import json
import logging
import sys
from collections.abc import Callable, Sequence
from typing import Any

from draccus.utils import DraccusException

from tasa_data.log import setup_logging

log = logging.getLogger(__name__)


# A subcommand of `run_subcommands`: (config class, function run with the parsed config, one-line help).
Subcommand = tuple[type, Callable[[Any], int | None], str]


class CliError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


_OS_ERROR_ADVICE = {
    errno.EROFS: "the file system is read-only: copy the dataset to a writable place for this command "
    "(info, check, export and coverage read a read-only dataset where it is)",
    errno.EACCES: "permission denied: check the owner and mode of the folder (or run as its owner)",
    errno.EPERM: "not permitted: check the owner and mode of the folder (or run as its owner)",
    errno.ENOSPC: "no space left on the device: free space and run again",
    errno.EDQUOT: "disk quota exceeded: free space and run again",
    errno.EEXIST: "a file is in the way: check the path (a folder is expected there)",
    errno.ENOTDIR: "part of the path is a file, not a folder: check the path",
    errno.EISDIR: "it is a folder, not a file: check the path",
}


def os_error_message(e: OSError) -> str | None:
    """One line naming the file and what to check for the OS errors an ordinary mistake causes (else None)."""
    advice = _OS_ERROR_ADVICE.get(e.errno or 0)
    if advice is None:
        return None
    where = e.filename if e.filename is not None else "a file"
    return f"cannot write {where}: {advice}" if e.errno == errno.EROFS else f"{where}: {advice}"


def _coerce(raw: str) -> Any:
    try:
        return json.loads(raw)
    except json.JSONDecodeError:
        return raw


def _root_message(e: BaseException) -> str:
    """The most specific message in an exception chain (draccus wraps a config's own ValueError)."""
    messages = []
    seen: set[int] = set()
    link: BaseException | None = e
    while link is not None and id(link) not in seen:
        seen.add(id(link))
        text = str(link).strip()
        if text:
            messages.append(text.splitlines()[-1])
        link = link.__cause__ or link.__context__
    if not messages:
        return "invalid arguments"
    # draccus' own wrapper says only "Couldn't instantiate ...": the config's reason is deeper.
    return messages[-1] if messages[0].startswith("Couldn't instantiate") else messages[0]


def fold_dict_args(argv: Sequence[str], prefixes: Sequence[str]) -> list[str]:
    """Turn `--condition.diameter=0.7 --condition.angle=-20` into `--condition={"diameter": 0.7, ...}`.

    draccus does not accept dotted keys into a dict field; lerobot users expect them.
    """
    out: list[str] = []
    folded: dict[str, dict[str, Any]] = {}
    args = list(argv)
    i = 0
    while i < len(args):
        arg = args[i]
        matched = False
        for prefix in prefixes:
            head = f"--{prefix}."
            if arg.startswith(head):
                key_val = arg[len(head) :]
                if "=" in key_val:
                    key, val = key_val.split("=", 1)
                elif i + 1 < len(args):
                    key, val = key_val, args[i + 1]
                    i += 1
                else:
                    raise CliError(f"{arg} needs a value, e.g. {arg}=VALUE")
                folded.setdefault(prefix, {})[key] = _coerce(val)
                matched = True
                break
        if not matched:
            out.append(arg)
        i += 1
    for prefix, d in folded.items():
        out.append(f"--{prefix}={json.dumps(d)}")
    return out


def normalise_argv(argv: Sequence[str]) -> list[str]:
    """Accept `--log-level` for `--log_level` and `--flag value` pairs as draccus does."""
    out = []
    for arg in argv:
        if arg.startswith("--log-level"):
            arg = "--log_level" + arg[len("--log-level") :]
        out.append(arg)
    return out


def parse_config[T](config_class: type[T], argv: Sequence[str], prog: str, dict_fields: Sequence[str] = ()) -> T:
    """Parse argv into `config_class` with draccus; `--help` prints the fields and exits 0."""
    import draccus

    args = fold_dict_args(normalise_argv(argv), dict_fields)
    try:
        return draccus.parse(config_class=config_class, args=args, prog=prog)
    except AttributeError as e:  # draccus' decoder meets a config file of the wrong shape (a list, a string)
        raise CliError(f"the config does not have the shape of {config_class.__name__} ({e}): check the file") from e


def run_main[T](
    main: Callable[[T], int | None],
    config_class: type[T],
    prog: str,
    argv: Sequence[str] | None = None,
    dict_fields: Sequence[str] = (),
) -> int:
    """Parse, set up logging from the config's `log_level`, run, and turn errors into one-line exits."""
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        try:
            cfg = parse_config(config_class, argv, prog, dict_fields)
        except (ValueError, TypeError, AttributeError, DraccusException) as e:  # bad flags or config file
            raise CliError(_root_message(e)) from e
        setup_logging(getattr(cfg, "log_level", "INFO"))
        rc = main(cfg)
        return int(rc or 0)
    except CliError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a read-only dataset, a file where a folder belongs, a full disk: not a traceback
        message = os_error_message(e)
        if message is None:
            raise
        log.debug("%s failed", prog, exc_info=True)
        print(f"{prog}: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130


def run_subcommands(
    commands: dict[str, Subcommand],
    prog: str,
    argv: Sequence[str] | None = None,
    dict_fields: Sequence[str] = (),
) -> int:
    """`prog SUBCOMMAND [--flags]`: each subcommand is (config class, function, one-line help)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(f"usage: {prog} SUBCOMMAND [--options]   ({prog} SUBCOMMAND --help for its options)\n")
        for name, (_, _, help_text) in commands.items():
            print(f"  {name:<18} {help_text}")
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in commands:
        print(f"{prog}: error: unknown subcommand {name!r}; choose from {', '.join(commands)}", file=sys.stderr)
        return 2
    config_class, fn, _ = commands[name]
    return run_main(fn, config_class, f"{prog} {name}", rest, dict_fields)
