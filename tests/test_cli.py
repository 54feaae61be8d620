"""`--help` of `ace0 reconstruct`, `ns-process-data ace0` and `ace0-benchmark`: the everyday options first, the tuning knobs
in one group after them, one default per option and no None among the choices; the flags keep their names."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from dataclasses import fields
from pathlib import Path

import pytest
import tyro

from ace0_core.cli import Commands
from ace0_core.config import OPTION_GROUPS, ReconstructionConfig, StartOptions
from benchmark import registry

REPO = Path(__file__).resolve().parents[1]

EVERYDAY = ("--device", "--precision", "--preset {cpu,paper}", "--masks DIR", "--focal PX", "--max-images")
EVERYDAY += ("--init-from PATH", "--refine-only", "--resume", "--overwrite")
ADVANCED = ("--schedule-scale", "--refit-scale", "--num-seeds", "--refine-poses, --no-refine-poses", "--no-polish")


def _help(module: str, *command: str) -> str:
    env = dict(os.environ, COLUMNS="100")  # one column of option groups, as in a terminal
    result = subprocess.run(
        [sys.executable, "-m", module, *command, "--help"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    assert result.returncode == 0, result.stderr
    return result.stdout


def _options(text: str) -> list[str]:
    """Each option of `--help` as one line: its flags and its help, wrapped lines joined."""
    options: list[str] = []
    for line in text.splitlines():
        inner = line.strip().strip("│")
        row = inner.strip()
        # An option's flags start its row; a flag named in a wrapped help line sits in the help column.
        if row.startswith("-") and len(inner) - len(inner.lstrip()) <= 2:
            options.append(row)
        elif line.lstrip().startswith(("╭", "╰")):
            options.append("")  # a group's heading or end: its description is no option's help
        elif options and options[-1] and row:
            options[-1] += " " + row
    return [option for option in options if option]


@pytest.mark.parametrize(
    "module, command, own",
    [("ace0_core.cli", "reconstruct", "--images"), ("ace0_nerfstudio.process_data", "ace0", "--colmap-export")],
)
def test_help_shows_everyday_options_then_one_advanced_group(module, command, own):
    text = _help(module, command)
    options = _options(text)
    assert "{None" not in text
    assert not [option for option in options if option.count("(default:") > 1]
    assert text.count("advanced options") == 1
    heading = text.index("advanced options")
    for flag in (own, *EVERYDAY):
        assert -1 < text.find(flag) < heading, f"{flag} is not among the everyday options"
    for flag in ADVANCED:
        assert text.find(flag) > heading, f"{flag} is not among the advanced options"
    for f in fields(ReconstructionConfig):
        flag = f"--{f.name.replace('_', '-')}"
        assert [o for o in options if re.match(rf"{flag}[ ,]", o)], f"ReconstructionConfig.{f.name} has no {flag}"


def test_the_groups_keep_the_flag_names_and_the_defaults():
    def parse(*args: str):
        return tyro.cli(
            Commands, args=["reconstruct", "--images", "in", "--output", "out", *args], registry=OPTION_GROUPS
        )

    plain = parse()
    assert plain.engine == ReconstructionConfig() and plain.start == StartOptions()
    given = parse(
        *("--preset", "paper", "--schedule-scale", "0.5", "--no-polish", "--max-images", "5", "--refine-poses"),
        *("--focal", "300", "--masks", "m", "--device", "cpu", "--init-from", "x", "--resume"),
    )
    expected = dict(preset="paper", schedule_scale=0.5, polish=False, max_images=5, refine_poses=True, focal=300.0)
    assert given.engine == ReconstructionConfig(**expected, masks=Path("m"), device="cpu")
    assert given.start == StartOptions(init_from=Path("x"), resume=True)


def test_benchmark_help_has_one_default_per_option_and_no_none():
    text = _help("benchmark.cli")
    options = _options(text)
    assert "{None" not in text
    assert not [option for option in options if option.count("(default:") > 1]
    for flag in ("--device STR", "--nerf-scenes NAME", "--nerf-threads INT", "--sizes INT", "--time-budget SECONDS"):
        assert [o for o in options if o.startswith(flag)], f"{flag} is not in the benchmark's --help"
    methods = next(o for o in options if o.startswith("--methods"))
    assert set(registry.DESCRIPTIONS) == set(registry.METHODS)
    for name, description in registry.DESCRIPTIONS.items():
        assert f"{name} ({description})" in methods, f"--methods' help does not describe {name}"
