"""The benchmark's methods by name: ACE0 variants, COLMAP baselines and the reference."""

from __future__ import annotations

from typing import Callable

from ace0_core.common.errors import Ace0Error
from benchmark.colmap import ColmapMethod, SparseColmapAce0Method
from benchmark.methods import Ace0Method, Method, ReferenceMethod

_ENTRIES: dict[str, tuple[str, Callable[[str], Method]]] = {
    "ace0": ("default config: two-view seed depth", lambda device: Ace0Method(device)),
    "ace0-constant-depth": (
        "ACE0 with a constant seed depth",
        lambda device: Ace0Method(device, "ace0-constant-depth", "constant"),
    ),
    "ace0-no-polish": (
        "ACE0's own poses, without the bundle-adjustment polish",
        lambda device: Ace0Method(device, "ace0-no-polish", polish=False),
    ),
    "ace0-match-register": (
        "ACE0 --match-register",
        lambda device: Ace0Method(device, "ace0-match-register", match_register=True),
    ),
    "ace0-short-side-240": (
        "ACE0 at a 240-px working resolution: small images are not enlarged to the default 480",
        lambda device: Ace0Method(device, "ace0-short-side-240", short_side=240),
    ),
    "ace0-masks": (
        "ACE0 --masks with the scene's masks/ folder",
        lambda device: Ace0Method(device, "ace0-masks", masks=True),
    ),
    "ace0-loop": (
        "ACE0's own loop alone, the paper's method: no polish, no extension, every round in full",
        lambda device: Ace0Method(device, "ace0-loop", polish=False, extend=False, short_rounds=False),
    ),
    "ace0-full-rounds": (
        "ACE0 --no-short-rounds",
        lambda device: Ace0Method(device, "ace0-full-rounds", short_rounds=False),
    ),
    "ace0-min-new-share-0.1": (
        "ACE0 --min-new-share 0.1: the loop also ends after a round that registers under 10% of the images new, "
        "the polish and extension pose the rest",
        lambda device: Ace0Method(device, "ace0-min-new-share-0.1", min_new_share=0.1),
    ),
    "ace0-min-new-share-0.05": (
        "ACE0 --min-new-share 0.05: the same with 5%",
        lambda device: Ace0Method(device, "ace0-min-new-share-0.05", min_new_share=0.05),
    ),
    "sparse-colmap-ace0": (
        "COLMAP on every 3rd image, then ACE0 --init-from that model with all images",
        lambda device: SparseColmapAce0Method(device),
    ),
    "colmap": ("pycolmap defaults", lambda device: ColmapMethod("colmap", fast=False)),
    "colmap-fast": ("COLMAP's low-quality settings", lambda device: ColmapMethod("colmap-fast", fast=True)),
    "colmap-sequential": (
        "sequential matching of the next 10 images by name, for video",
        lambda device: ColmapMethod("colmap-sequential", matching="sequential"),
    ),
    "colmap-global": (
        "exhaustive matching, COLMAP's global mapper",
        lambda device: ColmapMethod("colmap-global", mapper="global"),
    ),
    "colmap-sequential-global": (
        "sequential matching, global mapper",
        lambda device: ColmapMethod("colmap-sequential-global", matching="sequential", mapper="global"),
    ),
    "reference": ("the scene's reference poses, an upper bound", lambda device: ReferenceMethod()),
}
"""Every method once: name -> (what it is, for `--help`; its constructor, given the torch device)."""

METHODS: dict[str, Callable[[str], Method]] = {name: make for name, (_, make) in _ENTRIES.items()}
"""Method name -> its constructor, given the torch device for the methods that use one."""

DESCRIPTIONS: dict[str, str] = {name: description for name, (description, _) in _ENTRIES.items()}
"""Method name -> what it is, for `ace0-benchmark --help`."""


def methods_help() -> str:
    """The `--methods` help: every method of METHODS with its description."""
    return "Methods to compare: " + ", ".join(f"{name} ({DESCRIPTIONS[name]})" for name in METHODS) + "."


def make_methods(names: list[str] | tuple[str, ...], device: str) -> list[Method]:
    """The methods of `names`, in that order; an unknown name is a one-line error."""
    unknown = [name for name in names if name not in METHODS]
    if unknown:
        raise Ace0Error(f"unknown method {unknown[0]!r}: choose from {', '.join(METHODS)}")
    if len(set(names)) != len(names):
        raise Ace0Error("a method is named twice in --methods: name each once")
    return [METHODS[name](device) for name in names]
