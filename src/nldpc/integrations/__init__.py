"""Adapters to the tools of the field: :mod:`nldpc.integrations.gym_env` (Gymnasium).

Each adapter module imports its optional dependency itself (``pip install 'nldpc[gym]'``), so
importing this package needs nothing beyond nldpc.
"""

from __future__ import annotations

__all__: list[str] = []
