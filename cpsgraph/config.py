"""One loader for every YAML configuration: pydantic validation turned into one clear line."""

from __future__ import annotations

import codecs
import os
from collections.abc import Hashable
from pathlib import Path
from typing import TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, ValidationError

from cpsgraph.errors import ConfigError, CpsError

ModelT = TypeVar("ModelT", bound=BaseModel)


class StrictModel(BaseModel):
    """Base of every configuration: an unknown field is an error, not silently ignored; so is a NaN or
    infinite number (YAML's ``.nan`` / ``.inf``), which no setting of a physical quantity means."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


def format_validation_error(source: str, exc: ValidationError, section: str = "") -> str:
    """``file: section.field.0.sub: message (and k more)``."""
    first = exc.errors()[0]
    where = ".".join([*([section] if section else []), *(str(part) for part in first["loc"])]) or "<root>"
    more = f" (and {exc.error_count() - 1} more)" if exc.error_count() > 1 else ""
    return f"{source}: {where}: {first['msg']}{more}"


def validate_config(data: object, model: type[ModelT], source: str = "<config>", section: str = "") -> ModelT:
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(source, exc, section)) from None


class _UniqueKeyLoader(yaml.SafeLoader):
    """YAML's safe loader refusing a key given twice in one mapping: PyYAML keeps the last silently,
    so ``trials: 1000000000`` above a later ``trials: 2`` would run two trials without a word."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict:
        seen: set = set()
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":  # "<<: *base": merged keys may be overridden
                continue
            key = self.construct_object(key_node, deep=deep)
            if not isinstance(key, Hashable):
                continue  # the base class reports an unhashable key
            if key in seen:
                line = key_node.start_mark.line + 1
                raise yaml.constructor.ConstructorError(None, None, f"line {line}: key {key!r} given twice")
            seen.add(key)
        return super().construct_mapping(node, deep)


def read_text(path: Path, error: type[CpsError] = ConfigError) -> str:
    """A text input as UTF-8 (a BOM allowed), whatever the locale; one ``error`` line naming the file,
    line and byte offset of an undecodable byte, or why the file cannot be read."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise error(f"{path}: cannot read ({exc.strerror or exc})") from None
    start = len(codecs.BOM_UTF8) if data.startswith(codecs.BOM_UTF8) else 0
    try:
        return data[start:].decode("utf-8")
    except UnicodeDecodeError as exc:
        offset = start + exc.start  # in the file, BOM included
        line = data.count(b"\n", 0, offset) + 1
        raise error(f"{path}: line {line}: not UTF-8 text (byte 0x{data[offset]:02x} at offset {offset})") from None


def read_yaml(path: str | os.PathLike[str]) -> dict:
    source = Path(path)
    if not source.is_file():
        raise ConfigError(f"{source}: file not found")
    try:
        data = yaml.load(read_text(source, ConfigError), Loader=_UniqueKeyLoader)  # noqa: S506 (a safe loader)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{source}: not valid YAML: {str(exc).splitlines()[0]}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping at the top level")
    return data


def load_config(path: str | os.PathLike[str], model: type[ModelT]) -> ModelT:
    """Read a YAML file into ``model``; relative ``*_path``/``*_file`` values resolve against the file."""
    return validate_config(read_yaml(path), model, str(path))
