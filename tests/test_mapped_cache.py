"""New memory-mapped cache files hold their disk space before any write, and a full disk is a one-line error."""

from __future__ import annotations

import errno
import os

import numpy as np
import pytest

from poclab.mapped_cache import reserved_memmap

needs_fallocate = pytest.mark.skipif(not hasattr(os, "posix_fallocate"), reason="the system has no posix_fallocate")


@needs_fallocate
def test_a_reserved_memmap_holds_its_disk_space_before_any_write(tmp_path):
    # a plain open_memmap file is sparse: the disk would run out only as pages are stored (SIGBUS)
    reserved = reserved_memmap(tmp_path / "reserved.npy", np.float32, (64, 1024, 64))  # 16 MiB
    assert (tmp_path / "reserved.npy").stat().st_blocks * 512 >= reserved.nbytes
    reserved[3] = 1.5
    reserved.flush()
    del reserved
    loaded = np.load(tmp_path / "reserved.npy", mmap_mode="r")
    assert loaded.shape == (64, 1024, 64) and loaded.dtype == np.float32
    np.testing.assert_array_equal(loaded[3], 1.5)
    np.testing.assert_array_equal(loaded[4], 0.0)


@needs_fallocate
def test_a_reserved_memmap_on_a_full_disk_is_an_error_naming_the_file_and_the_room(tmp_path, monkeypatch):
    def full(fd, offset, length):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "posix_fallocate", full)
    target = tmp_path / "cache.npy"
    with pytest.raises(OSError, match=r"the cache needs 1.00 GiB and [0-9.]+ GiB are free; free some space") as caught:
        reserved_memmap(target, np.float32, (2**28,))
    assert caught.value.errno == errno.ENOSPC and caught.value.filename == str(target)
    assert not target.exists()  # the sparse file is removed again


@needs_fallocate
def test_a_file_system_that_cannot_reserve_gets_a_plain_memory_map(tmp_path, monkeypatch):
    def unsupported(fd, offset, length):
        raise OSError(errno.EOPNOTSUPP, "Operation not supported")

    monkeypatch.setattr(os, "posix_fallocate", unsupported)
    array = reserved_memmap(tmp_path / "plain.npy", np.float16, (8, 4))
    array[:] = 2.0
    array.flush()
    del array
    np.testing.assert_array_equal(np.load(tmp_path / "plain.npy"), np.full((8, 4), 2.0, np.float16))


def test_a_cache_that_cannot_be_made_is_an_error_naming_it(tmp_path):
    target = tmp_path / "no" / "such" / "folder" / "cache.npy"
    with pytest.raises(FileNotFoundError) as caught:
        reserved_memmap(target, np.float32, (4,))
    assert caught.value.filename == str(target)
