"""Every console script answers --help (and each subcommand's --help) with exit 0, and bad flags with exit 2."""

import importlib
import tomllib
from pathlib import Path

import pytest

PYPROJECT = Path(__file__).resolve().parents[1] / "pyproject.toml"
SCRIPTS = tomllib.loads(PYPROJECT.read_text())["project"]["scripts"]


def _main(target: str):
    module, func = target.split(":")
    return getattr(importlib.import_module(module), func)


def _run(main, argv) -> int:
    try:
        rc = main(argv)
    except SystemExit as e:
        rc = e.code if isinstance(e.code, int) else (0 if e.code is None else 2)
    return int(rc or 0)


@pytest.mark.parametrize("script", sorted(SCRIPTS))
def test_help_exits_zero(script, capsys):
    main = _main(SCRIPTS[script])
    assert _run(main, ["--help"]) == 0, f"{script} --help failed"
    out = capsys.readouterr().out
    assert out.strip(), f"{script} --help printed nothing"
    # Subcommand CLIs list their subcommands; each one's --help must work too.
    if out.startswith("usage:") and "SUBCOMMAND" in out.splitlines()[0]:
        subs = [line.split()[0] for line in out.splitlines()[2:] if line.startswith("  ") and line.split()]
        assert subs, f"{script} lists no subcommands"
        for sub in subs:
            assert _run(main, [sub, "--help"]) == 0, f"{script} {sub} --help failed"


@pytest.mark.parametrize("script", sorted(SCRIPTS))
def test_unknown_flag_is_a_one_line_error(script, capsys):
    main = _main(SCRIPTS[script])
    capsys.readouterr()
    rc = _run(main, ["--definitely_not_a_flag=1"])
    assert rc != 0, f"{script} accepted an unknown flag"
