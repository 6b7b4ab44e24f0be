"""tasa-xela: the one-shot check against the fake shows the pressed taxel; bad input exits with one line."""

from __future__ import annotations

import json
import re

import pytest

from tasa_data.drivers.xela.cli import main
from tasa_data.drivers.xela.taxel_map import resolve_fingertip_map
from tasa_data.hand import DEFAULT_PROFILE

P = DEFAULT_PROFILE
PRESSED = P.taxels_per_tip // 2  # the fake demo presses the middle taxel of one tip


def _top_taxel_line(out: str, tip: str) -> str:
    lines = out.splitlines()
    i = next(k for k, line in enumerate(lines) if line.startswith(f"{tip} "))
    return lines[i + 1]


def test_one_shot_check_shows_the_pressed_taxel(capsys):
    rc = main(["--fake=true", "--duration_s=1.0", "--xela.baseline_s=0.3", "--log-level=WARNING"])
    out = capsys.readouterr().out
    assert rc == 0
    assert re.search(r"frames [1-9]\d*", out)
    first_tip = P.tip_names[0]  # the demo press starts on the first tip
    assert f"t{PRESSED:02d}[{PRESSED}]" in _top_taxel_line(out, first_tip)
    assert all(f"{tip} (sensor" in out for tip in P.tip_names)


def test_scan_labels_whole_sensor_taxels_with_their_tip(capsys):
    fmap = resolve_fingertip_map("allegro_set", P)
    flat = fmap.sources[0].taxels[PRESSED]
    # The fake's demo press runs on wall-clock time; on a loaded machine a one-shot window can fall
    # outside it, so allow a few tries (the labelling itself is deterministic).
    for _ in range(3):
        rc = main(
            [
                "--fake=true",
                "--scan=true",
                "--xela.fingertip_map=allegro_set",
                "--duration_s=1.0",
                "--xela.baseline_s=0.3",
                "--log-level=WARNING",
            ]
        )
        out = capsys.readouterr().out
        assert rc == 0
        top = out.splitlines()[2]  # header, "sensor 1 (...)", then the strongest taxel
        if f"taxel {flat:4d}" in top:
            break
    assert f"taxel {flat:4d}" in top and f"{P.tip_names[0]} t{PRESSED:02d}" in top


def test_explicit_map_from_dotted_flags(capsys):
    flags = [
        f"--xela.fingertip_map.{tip}={json.dumps(src)}"
        for tip, src in resolve_fingertip_map("per_tip", P).to_dict().items()
    ]
    rc = main(["--fake=true", "--duration_s=0.5", "--xela.baseline_s=0.2", "--log-level=WARNING", *flags])
    assert rc == 0
    assert "frames" in capsys.readouterr().out


@pytest.mark.parametrize(
    "argv",
    [
        ["--xela.fingertip_map=nope"],
        ["--xela.url=http://x"],
        ["--profile=six_fingers"],
        ["--fake=true", "--fake_layout=hexagonal"],
    ],
)
def test_bad_input_is_one_line_and_nonzero(argv, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("tasa-xela: error:")


def test_unreachable_server_names_the_url(capsys):
    assert main(["--xela.url=ws://127.0.0.1:9", "--xela.connect_timeout_s=0.3", "--log-level=ERROR"]) == 2
    assert "ws://127.0.0.1:9" in capsys.readouterr().err
