"""Where the real-data fixtures are, for the tests that read them.

    from tests.realdata_paths import WOMD_FILE, AV2_DIR, SHARED_AV2_DIR, shared_real
    path = shared_real() / "womd" / "motion_data_one_scenario.tfrecord"   # fails if missing

The WOMD sample may not be copied into this repository (its licence), so it is read from the
`shared/` folder that sits beside the project root: `REPO_ROOT.parent / "shared"`, or, failing
that, the first `shared/data/real` found walking up from REPO_ROOT. The AV2 sample is copied
into tests/data/av2 (with its NOTICE). A missing fixture is a test *failure*, never a skip:
`shared_real()` raises FileNotFoundError saying where it looked.
"""

from __future__ import annotations

from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
AV2_ID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"


def _candidates() -> list[Path]:
    first = REPO_ROOT.parent / "shared" / "data" / "real"
    return [first] + [p / "shared" / "data" / "real" for p in REPO_ROOT.parents]


def _find_shared_real() -> Path | None:
    for c in _candidates():
        if c.is_dir():
            return c
    return None


def shared_real() -> Path:
    """The `shared/data/real` folder; FileNotFoundError naming every place looked at."""
    found = _find_shared_real()
    if found is None:
        looked = ", ".join(str(c) for c in dict.fromkeys(_candidates()))
        raise FileNotFoundError(
            f"the real-data fixtures (a shared/data/real folder) were not found; looked in: "
            f"{looked}"
        )
    return found


_SHARED = _find_shared_real() or (REPO_ROOT.parent / "shared" / "data" / "real")
WOMD_FILE: Path = _SHARED / "womd" / "motion_data_one_scenario.tfrecord"
SHARED_AV2_DIR: Path = _SHARED / "av2" / AV2_ID
AV2_DIR: Path = REPO_ROOT / "tests" / "data" / "av2" / AV2_ID
