"""The benchmark's methods by name: ACE0 variants, COLMAP baselines and the reference."""

from __future__ import annotations

from functools import partial
from typing import Callable

from ace0_core.common.errors import Ace0Error
from benchmark.colmap import ColmapMethod, SparseColmapAce0Method
from benchmark.methods import Ace0Method, Method, ReferenceMethod

Factory = Callable[[str, str], Method]
"""(method name, torch device) -> the method."""


def _ace0(**options) -> Factory:
    """An ACE0 variant: `options` are Ace0Method's fields beside its device and name."""
    return lambda name, device: Ace0Method(device, name, **options)


def _colmap(**options) -> Factory:
    """A COLMAP baseline: `options` are ColmapMethod's fields beside its name."""
    return lambda name, device: ColmapMethod(name, **options)


_ENTRIES: dict[str, tuple[str, Factory]] = {
    "ace0": ("default config: two-view seed depth", _ace0()),
    "ace0-constant-depth": ("ACE0 with a constant seed depth", _ace0(depth_prior="constant")),
    "ace0-no-polish": ("ACE0's own poses, without the bundle-adjustment polish", _ace0(polish=False)),
    "ace0-match-register": ("ACE0 --match-register", _ace0(match_register=True)),
    "ace0-short-side-240": (
        "ACE0 at a 240-px working resolution: small images are not enlarged to the default 480",
        _ace0(short_side=240),
    ),
    "ace0-masks": ("ACE0 --masks with the scene's masks/ folder", _ace0(masks=True)),
    "ace0-loop": (
        "ACE0's own loop alone, the paper's method: no polish, no extension, every round in full",
        _ace0(polish=False, extend=False, short_rounds=False),
    ),
    "ace0-full-rounds": ("ACE0 --no-short-rounds", _ace0(short_rounds=False)),
    "ace0-min-new-share-0": (
        "ACE0 --min-new-share 0: the loop ends only by the paper's rule (under 1% growth), not after the cpu "
        "preset's round that registers under 10% of the images new",
        _ace0(min_new_share=0.0),
    ),
    "ace0-min-new-share-0.05": (
        "ACE0 --min-new-share 0.05: the loop ends after a round that registers under 5% of the images new",
        _ace0(min_new_share=0.05),
    ),
    "sparse-colmap-ace0": (
        "COLMAP on every 3rd image, then ACE0 --init-from that model with all images",
        lambda name, device: SparseColmapAce0Method(device, name=name),
    ),
    "colmap": ("pycolmap defaults", _colmap()),
    "colmap-fast": ("COLMAP's low-quality settings", _colmap(fast=True)),
    "colmap-masks": ("pycolmap defaults, no features where the scene's masks/ are black", _colmap(masks=True)),
    "colmap-sequential": (
        "sequential matching of the next 10 images by name, for video",
        _colmap(matching="sequential"),
    ),
    "colmap-global": ("exhaustive matching, COLMAP's global mapper", _colmap(mapper="global")),
    "colmap-sequential-global": (
        "sequential matching, global mapper",
        _colmap(matching="sequential", mapper="global"),
    ),
    "reference": ("the scene's reference poses, an upper bound", lambda name, device: ReferenceMethod(name)),
}
"""Every method once: name -> (what it is, for `--help`; its factory, given the name and the torch device).
The name is given to the method by its key, so no entry spells it twice."""

METHODS: dict[str, Callable[[str], Method]] = {name: partial(make, name) for name, (_, make) in _ENTRIES.items()}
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
