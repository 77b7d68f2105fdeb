"""Where the shared real recordings are (``../shared/realdata`` of the checkout; never copied into it).

``KINESYNC_REALDATA`` names the folder explicitly; else the checkout's sibling ``shared/realdata``; else the
development machine's ``/work/shared/realdata``. Tests that use a file skip when it is absent.
"""

from __future__ import annotations

import os
from pathlib import Path

_CANDIDATES = [
    *([Path(os.environ["KINESYNC_REALDATA"])] if os.environ.get("KINESYNC_REALDATA") else []),
    Path(__file__).resolve().parents[2] / "shared" / "realdata",
    Path("/work/shared/realdata"),
]
REALDATA: Path = next((p for p in _CANDIDATES if p.is_dir()), _CANDIDATES[0])
