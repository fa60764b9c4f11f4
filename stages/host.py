"""Where a job ran: recorded with every timing (planning times compare only within one host class)."""
from __future__ import annotations

import os
import platform
import socket
from pathlib import Path


def cpu_name() -> str:
    """The CPU model ("model name" of /proc/cpuinfo), else what platform knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def host_description() -> dict:
    """CPU model, logical cores, hostname and platform."""
    return {"cpu": cpu_name(), "cores": os.cpu_count(), "hostname": socket.gethostname(), "platform": platform.platform()}
