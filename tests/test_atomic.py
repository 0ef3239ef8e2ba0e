"""geo_common.atomic: a write leaves the old file or the new one, never half of one, and a write that fails leaves
nothing behind — not even the folders it made for the file (a download that cannot reach its server)."""
from __future__ import annotations

import pytest

from geo_common.atomic import atomic_path
from geo_common.errors import UserError


def test_a_failed_write_removes_the_folders_it_made_and_only_those(tmp_path):
    (tmp_path / "kept").mkdir()
    target = tmp_path / "kept" / "new" / "deep" / "file.bin"
    with pytest.raises(UserError, match="no server"):
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"half")
            raise UserError("no server")
    assert [p.name for p in tmp_path.iterdir()] == ["kept"] and not any((tmp_path / "kept").iterdir())
    with atomic_path(target) as tmp:  # a write that succeeds keeps them
        tmp.write_bytes(b"whole")
    assert target.read_bytes() == b"whole"


def test_a_folder_another_writer_filled_meanwhile_stays(tmp_path):
    target = tmp_path / "new" / "file.bin"
    with pytest.raises(RuntimeError):
        with atomic_path(target):
            (tmp_path / "new" / "theirs.bin").write_bytes(b"another writer's")
            raise RuntimeError("stop")
    assert [p.name for p in (tmp_path / "new").iterdir()] == ["theirs.bin"]


def test_a_failed_folder_write_removes_the_folders_it_made(tmp_path):
    from geo_common.atomic import atomic_folder

    with pytest.raises(UserError):
        with atomic_folder(tmp_path / "new" / "copy") as tmp:
            (tmp / "part").write_bytes(b"half")
            raise UserError("the copy failed")
    assert not any(tmp_path.iterdir())
