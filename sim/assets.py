"""Where the bundled models live: ``assets/`` in the repository, ``cbfrrt/assets`` in a wheel."""

from __future__ import annotations

from pathlib import Path

ASSETS_DIR = Path(__file__).resolve().parents[1] / "assets"
