"""Reading a user's TOML config (a build config, a training config): one place for what can be wrong
with the file itself, so every command says it in the same words and none of it is a traceback."""

from __future__ import annotations

import tomllib
from pathlib import Path

from .errors import ConfigError


def read_toml(path: str | Path, what: str, example: str) -> dict:
    """The parsed table of the TOML file at ``path``; a missing file, bytes that are not UTF-8 or text that
    is not TOML raise ``ConfigError`` naming the file (``what`` and ``example`` word the missing-file case:
    "build config", "configs/example-real.toml")."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such {what} (see {example})")
    try:
        return tomllib.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text (byte {exc.start}), so not a TOML {what}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot be read ({exc.strerror})") from None
