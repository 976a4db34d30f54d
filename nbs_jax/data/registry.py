"""`open_source("KIND:PATH[@key=value,...]")`: every source by one string.

`SOURCES` maps a kind to a factory that takes the rest of the spec (the part
after `KIND:`). Built-in kinds are registered lazily, as "module:attribute"
paths, so that importing `nbs_jax.data` does not import twenty readers (or h5py,
OpenEXR, TFDS) until one is opened. Other modules may add kinds with
`register_source` or by setting `SOURCES[kind]` directly.

Options after `@` are passed to the reader as keyword arguments, with Python
literals parsed (`@pass=final,split=TEST`, `@res=H`, `@scale=256.0`).
"""

from __future__ import annotations

import ast
import difflib
import importlib
from collections.abc import Callable
from typing import Any

from nbs_jax.data.sample import Source
from nbs_jax.errors import ConfigError

Factory = Callable[[str], Source]

# kind -> "module:attribute" of a class with `from_spec` (or a plain factory).
_BUILTIN = {
    "fsd": "nbs_jax.data.readers.fsd:FSD",
    "sceneflow": "nbs_jax.data.readers.sceneflow:SceneFlow",
    "flyingthings3d": "nbs_jax.data.readers.sceneflow:FlyingThings3D",
    "monkaa": "nbs_jax.data.readers.sceneflow:Monkaa",
    "driving": "nbs_jax.data.readers.sceneflow:Driving",
    "kitti2012": "nbs_jax.data.readers.kitti:Kitti2012",
    "kitti2015": "nbs_jax.data.readers.kitti:Kitti2015",
    "eth3d": "nbs_jax.data.readers.eth3d:ETH3D",
    "middlebury": "nbs_jax.data.readers.middlebury:Middlebury",
    "tartanair": "nbs_jax.data.readers.tartanair:TartanAir",
    "tartanground": "nbs_jax.data.readers.tartanair:TartanGround",
    "fallingthings": "nbs_jax.data.readers.fallingthings:FallingThings",
    "vkitti2": "nbs_jax.data.readers.vkitti2:VirtualKitti2",
    "sintel": "nbs_jax.data.readers.sintel:SintelStereo",
    "instereo2k": "nbs_jax.data.readers.instereo2k:InStereo2K",
    "crestereo": "nbs_jax.data.readers.crestereo:CREStereo",
    "spring": "nbs_jax.data.readers.spring:Spring",
    "irs": "nbs_jax.data.readers.irs:IRS",
    "unrealstereo4k": "nbs_jax.data.readers.unrealstereo4k:UnrealStereo4K",
    "smd": "nbs_jax.data.readers.unrealstereo4k:UnrealStereo4K",
    "infinigen_sv": "nbs_jax.data.readers.infinigen:InfinigenSV",
    "jing2024": "nbs_jax.data.readers.infinigen:InfinigenSV",
    "infinigen_stereo": "nbs_jax.data.readers.infinigen:InfinigenStereo",
    "yan2025": "nbs_jax.data.readers.infinigen:InfinigenStereo",
    "booster": "nbs_jax.data.readers.booster:Booster",
    "xyz_ibd": "nbs_jax.data.readers.xyz_ibd:XYZIBD",
    "folder": "nbs_jax.data.readers.folder:Folder",
    "packed": "nbs_jax.data.packed:PackedSource",
    "tfds": "nbs_jax.data.tfds_packed:TfdsPackedSource",
    "synthetic": "nbs_jax.data.synthetic:SyntheticStereo",
}


def _lazy(target: str) -> Factory:
    module_name, attr = target.split(":")

    def factory(spec: str) -> Source:
        obj: Any = importlib.import_module(module_name)
        for part in attr.split("."):
            obj = getattr(obj, part)
        return obj.from_spec(spec) if hasattr(obj, "from_spec") else obj(spec)

    factory.__qualname__ = f"lazy({target})"
    return factory


SOURCES: dict[str, Factory] = {kind: _lazy(target) for kind, target in _BUILTIN.items()}


def register_source(kind: str, factory: Factory | None = None):
    """Registers `factory(rest_of_spec) -> source` under `kind`; usable as a decorator.

    A class with a `from_spec` classmethod may be registered directly.
    """

    def add(f):
        SOURCES[kind] = f.from_spec if hasattr(f, "from_spec") else f
        return f

    return add if factory is None else add(factory)


def split_spec(spec: str) -> tuple[str, str]:
    """'kitti2015:/data/kitti' -> ('kitti2015', '/data/kitti')."""
    kind, sep, rest = spec.partition(":")
    if not sep or not kind:
        raise ConfigError(
            f"data spec '{spec}' is not of the form KIND:PATH (kinds: {', '.join(sorted(SOURCES))})"
        )
    return kind.strip().lower(), rest


def _parse_value(text: str) -> Any:
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def parse_options(rest: str) -> tuple[str, dict[str, Any]]:
    """'/data/x@pass=final,res=H' -> ('/data/x', {'pass': 'final', 'res': 'H'}).

    Values are Python literals where they parse (`256`, `True`, `(1, 2)`), else
    strings. Commas inside brackets do not split options.
    """
    path, sep, text = rest.partition("@")
    options: dict[str, Any] = {}
    if not sep:
        return path, options
    items, depth, current = [], 0, ""
    for ch in text:
        depth += ch in "([{"
        depth -= ch in ")]}"
        if ch == "," and depth == 0:
            items.append(current)
            current = ""
        else:
            current += ch
    items.append(current)
    for item in filter(None, (i.strip() for i in items)):
        key, eq, value = item.partition("=")
        if not eq:
            raise ConfigError(f"data option '{item}' in '{rest}' is not of the form key=value")
        options[key.strip()] = _parse_value(value.strip())
    return path, options


def open_source(spec: str) -> Source:
    """Opens any source: `open_source("middlebury:/data/MiddEval3@res=H")`."""
    kind, rest = split_spec(spec)
    if kind not in SOURCES:
        close = difflib.get_close_matches(kind, list(SOURCES), n=3)
        hint = f"; did you mean {', '.join(close)}?" if close else ""
        raise ConfigError(
            f"unknown data kind '{kind}' in '{spec}'{hint} (kinds: {', '.join(sorted(SOURCES))})"
        )
    return SOURCES[kind](rest)
