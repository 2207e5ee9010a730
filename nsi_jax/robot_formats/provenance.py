"""The provenance line of an exported robot-side file: the canonical file's ``meta`` as JSON.

:func:`nsi_jax.robot_formats.write` writes each header line after ``"# "``, so YAML loaders
ignore it; ``nsi-jax export`` puts :func:`provenance_line` among them (spec, objective,
settings, held-out metrics) and ``nsi-jax check`` reads it back with :func:`read_provenance`.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any

from ..errors import ConfigError

PROVENANCE_KEY = "nsi_jax_provenance: "
"""Start of the header line (after its ``"# "``) that holds the provenance."""


def provenance_line(provenance: Mapping[str, Any]) -> str:
    """The header line (without its ``"# "``) holding ``provenance`` as one line of JSON."""
    return PROVENANCE_KEY + json.dumps(provenance, sort_keys=True, default=str)


def read_provenance(text: str) -> dict[str, Any]:
    """The provenance of an exported file's ``text`` ({} if it has none); ConfigError for a
    line that is not valid JSON."""
    prefix = "# " + PROVENANCE_KEY
    for line in text.splitlines():
        if line.startswith(prefix):
            try:
                doc = json.loads(line[len(prefix) :])
            except json.JSONDecodeError as e:
                raise ConfigError(f"provenance comment is not valid JSON: {e}") from e
            return doc if isinstance(doc, dict) else {}
    return {}
