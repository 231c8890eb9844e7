"""Durable state: atomic files in the state directory.

Each loop's state is one msgpack file, ``loops/<loop id with '/' as '.'>.msgpack`` ('.' is not
allowed in loop ids, so the mapping is one to one). A write goes to a temporary file in the same
directory, is fsynced, then renamed over the old one, so that a crash leaves either the old or
the new state, never a torn one.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import msgpack


def write_atomic(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    fsync_dir(path.parent)


def fsync_dir(path: Path) -> None:
    """Make the renames in a directory durable."""
    dir_fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


class StateStore:
    """Loop states and the Zenoh-registered entries under one directory."""

    def __init__(self, root: Path | str):
        self.root = Path(root)
        self.loops_dir = self.root / "loops"
        self.loops_dir.mkdir(parents=True, exist_ok=True)
        self.registry_path = self.root / "registry.msgpack"

    def _loop_path(self, loop: str) -> Path:
        return self.loops_dir / (loop.replace("/", ".") + ".msgpack")

    def save_loop(self, loop: str, state: dict | bytes) -> None:
        """Save a state, given as a dict or as its msgpack bytes."""
        data = state if isinstance(state, bytes) else msgpack.packb(state, use_bin_type=True)
        write_atomic(self._loop_path(loop), data)

    def save_loops(self, states) -> None:
        """Save many states, an iterable of ``(loop, bytes)``, with one sync: each is written to
        a temporary file as it comes (so that only one is in memory at a time), all are synced
        at once (``sync()``, instead of an fsync each: a flush of thousands of loops), then each
        is renamed over its old one. A crash leaves every file old or new, never torn."""
        temps = []
        try:
            for loop, data in states:
                path = self._loop_path(loop)
                fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
                temps.append((tmp, path))
                with os.fdopen(fd, "wb") as f:
                    f.write(data)
            if not temps:
                return
            os.sync()
            while temps:
                tmp, path = temps.pop()
                os.replace(tmp, path)
        finally:
            for tmp, _ in temps:
                try:
                    os.unlink(tmp)
                except FileNotFoundError:
                    pass
        fsync_dir(self.loops_dir)

    def load_loop(self, loop: str) -> dict | None:
        """The saved state, or None; an unreadable file is moved aside and reported by raising."""
        path = self._loop_path(loop)
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            return None
        try:
            return msgpack.unpackb(data, raw=False, strict_map_key=False)
        except Exception as exc:
            aside = path.with_suffix(".corrupt")
            os.replace(path, aside)
            raise ValueError(f"state file {path} is unreadable ({exc}); moved to {aside}") from None

    def delete_loop(self, loop: str) -> None:
        try:
            self._loop_path(loop).unlink()
        except FileNotFoundError:
            pass

    def save_registry(self, entries: dict[str, dict]) -> None:
        write_atomic(self.registry_path, msgpack.packb(entries, use_bin_type=True))

    def load_registry(self) -> dict[str, dict]:
        try:
            return msgpack.unpackb(self.registry_path.read_bytes(), raw=False)
        except FileNotFoundError:
            return {}
