"""Filesystem faults for tests: what chmod cannot simulate when the tests run as root."""
from __future__ import annotations

import errno
import os


def read_only(monkeypatch, folder) -> None:
    """`folder` as on a read-only mount: creating anything in it fails with EROFS."""
    real_open, real_mkdir = os.open, os.mkdir
    folder = str(folder)

    def inside(path) -> bool:
        return os.path.abspath(os.fspath(path)).startswith(folder + os.sep)

    def open_(path, flags, *args, **kwargs):
        if inside(path) and flags & os.O_CREAT:
            raise OSError(errno.EROFS, "Read-only file system", os.fspath(path))
        return real_open(path, flags, *args, **kwargs)

    def mkdir_(path, *args, **kwargs):
        if inside(path):
            raise OSError(errno.EROFS, "Read-only file system", os.fspath(path))
        return real_mkdir(path, *args, **kwargs)

    monkeypatch.setattr(os, "open", open_)
    monkeypatch.setattr(os, "mkdir", mkdir_)
