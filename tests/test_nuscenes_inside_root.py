"""nuScenes discovery's folder-cached inside-root check refuses what limits.inside_root refuses: a file
that is a symlink out of the source, a folder that is one, a ``..`` escape, an absolute path; it takes
files inside, symlinks that stay inside included."""

import os

import pytest

from cola_etl.converters import nuscenes
from cola_etl.converters.limits import inside_root
from cola_etl.schema.errors import BadInputError


@pytest.fixture
def tree(tmp_path):
    root = tmp_path / "nus"
    (root / "samples" / "LIDAR_TOP").mkdir(parents=True)
    (root / "samples" / "LIDAR_TOP" / "a.pcd.bin").write_bytes(b"")
    (tmp_path / "outside").mkdir()
    (tmp_path / "outside" / "x.pcd.bin").write_bytes(b"")
    os.symlink(tmp_path / "outside" / "x.pcd.bin", root / "samples" / "LIDAR_TOP" / "out.pcd.bin")
    os.symlink(root / "samples" / "LIDAR_TOP" / "a.pcd.bin", root / "samples" / "LIDAR_TOP" / "in.pcd.bin")
    os.symlink(tmp_path / "outside", root / "samples" / "EXT")
    return root


INSIDE = ["samples/LIDAR_TOP/a.pcd.bin", "samples/LIDAR_TOP/in.pcd.bin", "samples/LIDAR_TOP/missing.pcd.bin",
          "samples/LIDAR_TOP/../LIDAR_TOP/a.pcd.bin", "samples/.."]
OUTSIDE = ["samples/LIDAR_TOP/out.pcd.bin", "samples/EXT/x.pcd.bin", "samples/LIDAR_TOP/../../../outside/x.pcd.bin",
           "/etc/hostname", "../outside/x.pcd.bin", "samples/LIDAR_TOP/a\x00.pcd.bin", ""]


def test_same_verdicts_as_inside_root(tree):
    folders: dict[str, bool] = {}
    for relative in INSIDE * 2:  # twice: the second time from the folders' kept verdicts
        nuscenes._inside_root(tree, relative, tree / "sample_data.json", "filename", folders)
        inside_root(tree, relative, tree / "sample_data.json", "filename")
    for relative in OUTSIDE * 2:
        with pytest.raises(BadInputError) as expected:
            inside_root(tree, relative, tree / "sample_data.json", "filename")
        with pytest.raises(BadInputError) as got:
            nuscenes._inside_root(tree, relative, tree / "sample_data.json", "filename", folders)
        assert got.value.problem == expected.value.problem
    assert folders["samples/LIDAR_TOP"] is True and folders["samples/EXT"] is False
