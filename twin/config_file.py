"""Trainer configs from TOML files (``[trainer]`` table or top level) and ``k=v`` sets.

``--config NAME`` picks a shipped config by name (``default``, ``paper``: ``twin/configs/``),
as ``--scenario NAME`` does; anything else is read as a path.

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


CONFIG_DIR = Path(__file__).resolve().parent / "configs"


def shipped_configs() -> list[str]:
    """Names of the trainer configs shipped in ``twin/configs/`` (``default``, ``paper``)."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.toml"))


def resolve_config(name_or_path: str) -> Path:
    """A shipped config by name (``paper``), like scenarios, or a TOML file by path."""
    s = str(name_or_path)
    p = Path(s)
    if p.suffix != ".toml" and "/" not in s and (CONFIG_DIR / f"{s}.toml").is_file():
        return CONFIG_DIR / f"{s}.toml"
    if not p.is_file():
        raise ConfigError(
            f"trainer config {s!r} is neither a shipped config "
            f"({', '.join(shipped_configs())}) nor a file"
        )
    return p


def load_trainer_config(path: str | None, sets: list[str] | None) -> TrainerConfig:
    """A trainer config from a shipped name or a TOML file, and ``k=v`` sets (the sets win)."""
    cfg = TrainerConfig()
    if path:
        path = str(resolve_config(path))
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
