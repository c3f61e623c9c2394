"""Recipes: named settings for several commands at once (`--config scannet`).

A recipe is a YAML file with a `commands` mapping: per command, option defaults (spelt as
the option's destination, `batch_size` for `--batch-size`) and, for the commands that map
scenes, a `mapper` mapping of pipeline settings. `--config` takes a packaged recipe's name,
a recipe file, or (for the mapping commands) a plain file of pipeline settings.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import yaml


@dataclass(frozen=True)
class Config:
    """What a `--config` value gives one command."""

    source: str
    options: dict[str, Any] = field(default_factory=dict)  # option defaults for the command
    mapper: dict[str, Any] = field(default_factory=dict)  # MapperConfig settings
    is_recipe: bool = False


def packaged() -> list[str]:
    """Names of the recipes that ship with semlaps."""
    return sorted(p.name[: -len(".yaml")] for p in resources.files(__package__).iterdir() if p.name.endswith(".yaml"))


def _read(value: str) -> tuple[str, Any]:
    path = Path(value)
    if not path.exists() and value in packaged():
        text = resources.files(__package__).joinpath(f"{value}.yaml").read_text()
        return f"recipe '{value}'", yaml.safe_load(text)
    if not path.is_file():
        raise ValueError(f"--config {value}: no such file, and no packaged recipe of that name (have: "
                         f"{', '.join(packaged())})")  # fmt: skip
    try:
        return str(path), yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError) as e:
        raise ValueError(f"{path}: cannot read the config ({e})") from e


def load(value: str, command: str, takes_mapper: bool) -> Config:
    """The settings `--config value` gives `command`. A recipe without a section for the
    command gives it nothing; a plain settings file is only for commands that map."""
    source, data = _read(value)
    if not isinstance(data, dict):
        raise ValueError(f"{source}: expected a mapping of settings")
    if "commands" not in data:
        if not takes_mapper:
            raise ValueError(f"{source}: a file of pipeline settings; {command} takes a recipe (with 'commands')")
        return Config(source, mapper=data)
    commands = data["commands"]
    if not isinstance(commands, dict):
        raise ValueError(f"{source}: 'commands' must map command names to their settings")
    section = dict(commands.get(command) or {})
    mapper = section.pop("mapper", None) or {}
    if mapper and not takes_mapper:
        raise ValueError(f"{source}: {command} has no pipeline settings, but the recipe gives it 'mapper'")
    return Config(source, options=section, mapper=dict(mapper), is_recipe=True)
