"""Settings files: an `EmbedConfig` written as YAML, as the files in `configs/` are, for
`lsvdb embed --settings FILE` and for Python (`load_embed_config(FILE)`).

    masks:                  # the mask generator, then its fields
      generator: sam        # sam (SAMMasksConfig) or felzenszwalb (FelzenszwalbMasksConfig)
      checkpoint: sam_vit_h_4b8939.pth
      image_encoder_bf16: true
    encoder:                # OpenCLIPEncoderConfig's fields; `encoder: tiny` is the project's test model
      model_name: ViT-B-16
      pretrained: laion2b_s34b_b88k
    store:                  # StoreConfig's fields
      index: ivf
    contributors_k: 8       # EmbedConfig's own fields

A field left out keeps its default. Every name and value is checked against the dataclass
it belongs to before anything runs: a misspelt name or a value of the wrong kind is an error
that names the file and the field. Relative paths (a checkpoint) are taken from the current
folder, as on the command line.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from pathlib import Path
from typing import Any, Literal, Union

from lang_splat_vdb.scene import EmbedConfig

_SECTIONS = ("masks", "encoder", "store")


class SettingsError(ValueError):
    """A settings file that cannot be read as an EmbedConfig; the message names the file and field."""


def load_embed_config(path: str | Path) -> EmbedConfig:
    """The EmbedConfig a YAML settings file describes (see the module docstring)."""
    import yaml

    path = Path(path)
    if not path.is_file():
        raise SettingsError(f"settings file {path} does not exist" + (" (it is a folder)" if path.is_dir() else "")
                            + "; the project's own are in configs/")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (yaml.YAMLError, UnicodeDecodeError) as e:
        raise SettingsError(f"{path} is not valid YAML: {e}") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise SettingsError(f"{path}: a settings file is a mapping of names to values (masks:, encoder:, "
                            f"contributors_k: ...), not a {type(data).__name__}")
    return embed_config_from_mapping(data, where=str(path))


def embed_config_from_mapping(data: dict, where: str = "settings") -> EmbedConfig:
    """EmbedConfig from a parsed settings mapping (what `load_embed_config` reads)."""
    from lang_splat_vdb.encode import OpenCLIPEncoderConfig, tiny_clip_config
    from lang_splat_vdb.masks import FelzenszwalbMasksConfig, SAMMasksConfig
    from lang_splat_vdb.store import StoreConfig

    data = dict(data)
    sections = {name: data.pop(name) for name in _SECTIONS if name in data}
    cfg = _dataclass_from(EmbedConfig, data, where, "", skip=_SECTIONS)
    if "masks" in sections:
        masks = _mapping(sections["masks"], f"{where}: masks")
        generators = {"sam": SAMMasksConfig, "felzenszwalb": FelzenszwalbMasksConfig}
        kind = masks.pop("generator", "sam")
        if kind not in generators:
            raise SettingsError(f"{where}: masks.generator={kind!r}: give one of {', '.join(generators)}")
        cfg.masks = _dataclass_from(generators[kind], masks, where, "masks.")
    if "encoder" in sections:
        enc = sections["encoder"]
        if enc == "tiny":
            cfg.encoder = tiny_clip_config()
        else:
            enc = _mapping(enc, f"{where}: encoder", "or the word tiny")
            cfg.encoder = _dataclass_from(OpenCLIPEncoderConfig, enc, where, "encoder.")
    if "store" in sections:
        cfg.store = _dataclass_from(StoreConfig, _mapping(sections["store"], f"{where}: store"), where, "store.")
    return cfg


def _mapping(value, where: str, alternative: str = "") -> dict:
    if not isinstance(value, dict):
        raise SettingsError(f"{where}: give a mapping of field names to values{' ' + alternative if alternative else ''}, "
                            f"not {value!r}")
    return dict(value)


def _dataclass_from(cls, values: dict, where: str, prefix: str, skip: tuple = ()):
    """cls(**values), each value checked against its field's annotation; errors name
    `where` (the file) and the field as `prefix + name`."""
    fields = {f.name for f in dataclasses.fields(cls) if f.init and f.name not in skip}
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for name, value in values.items():
        if name not in fields:
            known = ", ".join(sorted(fields | set(skip)))
            raise SettingsError(f"{where}: no setting {prefix}{name} ({cls.__name__} knows: {known})")
        kwargs[name] = _value(hints[name], value, f"{where}: {prefix}{name}")
    return cls(**kwargs)


def _value(tp, value: Any, where: str):
    """value checked against (and converted to) the annotation tp: bool, int, float, str,
    Path, Literal, Optional / unions of these, Tuple[X, ...] and fixed tuples."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is Union or origin is types.UnionType:
        if value is None and type(None) in args:
            return None
        errors = []
        for option in (a for a in args if a is not type(None)):
            try:
                return _value(option, value, where)
            except SettingsError as e:
                errors.append(str(e).rsplit(": give ", 1)[-1])
        raise SettingsError(f"{where}={value!r}: give " + " or ".join(errors)
                            + (" or null" if type(None) in args else ""))
    if origin is Literal:
        if any(type(value) is type(a) and value == a for a in args):  # true is not 1, nor 1 true
            return value
        raise SettingsError(f"{where}={value!r}: give one of {', '.join(repr(a) for a in args)}")
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise SettingsError(f"{where}={value!r}: give a list")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_value(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise SettingsError(f"{where}={value!r}: give a list of {len(args)}")
        return tuple(_value(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise SettingsError(f"{where}={value!r}: give true or false")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise SettingsError(f"{where}={value!r}: give a whole number")
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise SettingsError(f"{where}={value!r}: give a number")
    if tp is str:
        if isinstance(value, str):
            return value
        raise SettingsError(f"{where}={value!r}: give a text (in quotes if YAML reads it as something else)")
    if tp is Path:
        if isinstance(value, str) and value:
            return Path(value).expanduser()
        raise SettingsError(f"{where}={value!r}: give a path")
    raise SettingsError(f"{where}: a field of type {tp} cannot be set from a settings file")
