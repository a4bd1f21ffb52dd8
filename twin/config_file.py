"""Trainer configs from TOML files (``[trainer]`` table or top level) and ``k=v`` sets.

Reads a file, so it sits beside the pure modules rather than inside them; it uses the
standard library only. Every problem is a :class:`ConfigError` naming the file or flag.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

from hqm_twin.twin.errors import UsageError
from hqm_twin.twin.trainer import TrainerConfig


class ConfigError(UsageError):
    """A trainer config file or ``--set`` that cannot be used as written."""


def load_trainer_config(path: str | None, sets: list[str] | None) -> TrainerConfig:
    """A trainer config from a TOML file and ``k=v`` sets (the sets win)."""
    cfg = TrainerConfig()
    if path:
        try:
            d = tomllib.loads(Path(path).read_text())
        except OSError as e:
            raise ConfigError(f"cannot read trainer config {path}: {e.strerror}") from None
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{path} is not valid TOML: {e}") from None
        try:
            cfg = TrainerConfig.from_dict(d.get("trainer", d))
        except (TypeError, ValueError) as e:
            raise ConfigError(f"{path}: {e}") from None
    if sets:
        try:
            cfg = cfg.with_set(sets)
        except ValueError as e:
            raise ConfigError(f"--set: {e}") from None
    return cfg
