"""A build config and a training config that are not readable TOML give one typed error naming the file."""

from __future__ import annotations

import pytest

from cola_etl.pipeline.build import load_config as load_build_config
from cola_etl.schema.errors import ConfigError

pytest.importorskip("torch")
from cola_etl.training.config import load_config as load_train_config  # noqa: E402

LOADERS = {"build": load_build_config, "train": load_train_config}
BAD_FILES = {
    "not UTF-8": (b'build = "\xff\xfe"\n', "not UTF-8 text (byte 9)"),
    "not TOML": (b"build = [\n", "not valid TOML"),
}


@pytest.mark.parametrize("kind", sorted(LOADERS))
@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_an_unreadable_config_names_the_file(tmp_path, kind, case):
    content, said = BAD_FILES[case]
    path = tmp_path / "bad.toml"
    path.write_bytes(content)
    with pytest.raises(ConfigError) as caught:
        LOADERS[kind](path)
    assert str(caught.value).startswith(f"{path}: ") and said in str(caught.value)


@pytest.mark.parametrize("kind", sorted(LOADERS))
def test_a_missing_config_or_a_folder_names_the_path(tmp_path, kind):
    for path in (tmp_path / "absent.toml", tmp_path):
        with pytest.raises(ConfigError, match="no such"):
            LOADERS[kind](path)
