"""Benchmarks: each module's ``run(...)`` returns a JSON-able dict.

``softpcc bench {ik,fmu,cosim,study} --json`` prints it; BENCHMARKS.md holds
the figures, the machine and the command.  Speed is always reported as a
ratio against a baseline run in the same process.
"""

from __future__ import annotations

import os
import platform

import casadi as ca
import numpy as np
import scipy


def machine() -> dict:
    """CPU model, cores and versions."""
    cpu = platform.processor() or "?"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "platform": platform.platform(),
            "python": platform.python_version(), "numpy": np.__version__,
            "scipy": scipy.__version__, "casadi": ca.__version__}
