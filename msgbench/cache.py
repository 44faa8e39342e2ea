"""The content-addressed cache: where keyed artefacts live, and the one function that makes keys.

Demo sets (``data.demos``), streams (``policy.store``) and cells (``suite.plan``) are all
keyed here, so the same options give the same key wherever it is computed.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any


def cache_root() -> Path:
    """Where content-keyed artefacts live: ``$MSGBENCH_CACHE`` or ``~/.cache/msgbench``."""
    return Path(os.environ.get("MSGBENCH_CACHE", Path.home() / ".cache" / "msgbench"))


def content_key(payload: Any) -> str:
    """16 hex digits of the SHA-256 of ``payload`` as JSON with sorted keys (a value JSON
    cannot hold is written as its ``str``)."""
    blob = json.dumps(payload, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]
