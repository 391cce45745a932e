"""Fault injection for the kill-and-resume tests: SIGKILL this process at a chosen point.

Set TDLM_FAULT before the process starts:
    TDLM_FAULT=step:N            die just before MD step N is taken
    TDLM_FAULT=write:NAME:K      die halfway through the K-th atomic write of file NAME
Unset (the normal case) every hook is a comparison against None.
"""

from __future__ import annotations

import os
import signal

_SPEC = os.environ.get("TDLM_FAULT", "")
KILL_AT_STEP: int | None = int(_SPEC.split(":")[1]) if _SPEC.startswith("step:") else None
_WRITE = _SPEC.split(":")[1:] if _SPEC.startswith("write:") else None
_writes_seen = 0


def die() -> None:
    """SIGKILL ourselves: no cleanup, no flush, as a pre-empted or OOM-killed job."""
    os.kill(os.getpid(), signal.SIGKILL)


def during_write(name: str) -> bool:
    """True when the armed write fault fires for this write of `name`."""
    global _writes_seen
    if _WRITE is None or name != _WRITE[0]:
        return False
    _writes_seen += 1
    return _writes_seen == int(_WRITE[1])
