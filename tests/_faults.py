"""Fault injectors shared by the robustness tests (a full disk, ...), on the real code paths via monkeypatch."""
from __future__ import annotations

import errno
from pathlib import Path


def full_disk_at(name: str, monkeypatch) -> None:
    """Make ``Path.write_text`` of a file called ``name`` write half its text, then fail as a full disk does."""
    real = Path.write_text

    def write_text(self, data, *args, **kwargs):
        if self.name != name:
            return real(self, data, *args, **kwargs)
        real(self, data[: len(data) // 2])
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Path, "write_text", write_text)
