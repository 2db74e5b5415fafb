"""A latched DAMP that outlives the process: a fault's reason kept in a small file until ``reset``.

A runtime that is restarted (by systemd after a crash, or by hand) must not stand a robot up that was
e-stopped or fell: at boot the control loop finds the file and starts in DAMP, latched, with the
reason. Written atomically (temporary file, fsync, rename), so a power cut leaves the old file or the
new one, never half of one; an unreadable file counts as latched.
"""
from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path

log = logging.getLogger(__name__)


class LatchFile:
    def __init__(self, path: str | Path):
        self.path = Path(path)

    def read(self) -> str | None:
        """The latched reason, or None when nothing is latched."""
        try:
            data = json.loads(self.path.read_text())
            return str(data["reason"])
        except FileNotFoundError:
            return None
        except (OSError, ValueError, KeyError, TypeError) as e:  # damaged: latched all the same
            return f"unreadable latch file {self.path} ({type(e).__name__})"

    def set(self, reason: str) -> None:
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            tmp = self.path.with_suffix(".tmp")
            with open(tmp, "w") as f:
                json.dump({"reason": reason, "time": time.time()}, f)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, self.path)
        except OSError:  # the in-process latch holds regardless; say that the restart one failed
            log.exception("could not write the DAMP latch file %s", self.path)

    def clear(self) -> None:
        try:
            self.path.unlink(missing_ok=True)
        except OSError:
            log.exception("could not remove the DAMP latch file %s", self.path)
