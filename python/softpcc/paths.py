"""Where the repository's folders are: the one place that knows the checkout's layout.

softpcc runs from its source checkout (``pip install -e``); the FMU C
sources, the Modelica package, the scenarios and the build caches are
folders of that checkout.
"""

from __future__ import annotations

from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]
"""The checkout: the folder holding ``python/``, ``fmus/``, ``modelica/``, ``scenarios/``."""
