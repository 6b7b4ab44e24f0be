"""Stock `lerobot-calibrate` with the TaSA devices registered: `python -m tasa_data.lerobot_devices.calibrate ...`.

lerobot 0.6.1's `lerobot-calibrate` parses its arguments with plain draccus, so it ignores
`--robot.discover_packages_path` / `--teleop.discover_packages_path` and refuses `--teleop.type=tasa_leader`.
This entry point registers the configs, drops those arguments and runs lerobot's own `main()` unchanged.
"""

from __future__ import annotations

import sys

PLUGIN_ARG = "discover_packages_path"


def strip_plugin_args(args: list[str]) -> list[str]:
    """`args` without `--x.discover_packages_path=...` (or `--x.discover_packages_path VALUE`)."""
    out: list[str] = []
    skip = False
    for arg in args:
        if skip:
            skip = False
            continue
        key, sep, _ = arg.partition("=")
        if arg.startswith("--") and key.endswith(PLUGIN_ARG):
            skip = not sep
            continue
        out.append(arg)
    return out


def main(argv: list[str] | None = None) -> None:
    """Run lerobot's calibrate command on `argv` (default: the command line) with the plugins registered."""
    from lerobot.scripts import lerobot_calibrate

    # Importing the config modules registers --robot.type=tasa_follower and --teleop.type=tasa_leader.
    from tasa_data.lerobot_devices import config_tasa_follower, config_tasa_leader  # noqa: F401

    args = sys.argv[1:] if argv is None else list(argv)
    sys.argv = ["lerobot-calibrate", *strip_plugin_args(args)]
    lerobot_calibrate.main()


if __name__ == "__main__":
    main()
