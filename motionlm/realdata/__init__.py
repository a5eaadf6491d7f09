"""Real driving logs -> `motionlm.scene.Scene`: Waymo Open Motion (WOMD) and Argoverse 2 (AV2).

    from motionlm.realdata import list_records, read_record
    refs = list_records("womd", ["training.tfrecord-00000-of-01000"])   # cheap: framing only
    scene = read_record(refs[0])                                       # one Scene, validated

A *record* is the unit of conversion: one Scenario proto inside a TFRecord file (WOMD), one
scenario folder (AV2). `list_records` finds them without decoding (the conversion splits them
between workers); `read_record` decodes one. Both raise `RealDataError` naming the file (and
the record) on bad input: a CRC mismatch, a truncated file, a missing map file, a field out
of range.

Conventions shared by the readers (`womd.py`, `av2.py`):
- native 10 Hz and length (WOMD 91 steps, AV2 110), world frame as logged (x east, y north:
  y *up*, unlike highway-env's y down; the kinematics do not care, plots flip only highway-env);
- `Scene.env` is the format name ("womd" / "av2"), `Scene.current_step` the last observed step
  (WOMD 10, AV2 49), `Scene.ego` the SDC / AV track, `driver` "logged" for every agent;
- map polylines resampled every `POINT_SPACING` metres and cut into pieces of `POLYLINE_POINTS`
  points, as highway-env maps are (`motionlm.realdata.polylines`).
Only numpy (and pyarrow for AV2, imported when an AV2 record is read).
"""

from __future__ import annotations

from dataclasses import dataclass

FORMATS: tuple[str, ...] = ("womd", "av2")


class RealDataError(ValueError):
    """A real-data file or record is unreadable or invalid. The message names the file."""


@dataclass(frozen=True, order=True)
class RecordRef:
    """Where one scenario is: a file (WOMD) or a folder (AV2), and the record inside it."""

    format: str  # "womd" | "av2"
    path: str  # the TFRecord file (WOMD) or the scenario folder (AV2)
    index: int = 0  # record number inside the file (WOMD); 0 for AV2
    offset: int = 0  # byte offset of the record's header in the file (WOMD); 0 for AV2
    length: int = 0  # payload bytes (WOMD); 0 for AV2

    def name(self) -> str:
        """How error messages and progress bars name it."""
        return f"{self.path} record {self.index}" if self.format == "womd" else self.path


def list_records(fmt: str, paths: list[str]) -> list[RecordRef]:
    """Every record under `paths` (files or directories, searched in sorted order)."""
    if fmt == "womd":
        from motionlm.realdata.womd import list_womd_records

        return list_womd_records(paths)
    if fmt == "av2":
        from motionlm.realdata.av2 import list_av2_records

        return list_av2_records(paths)
    raise RealDataError(f"unknown real-data format {fmt!r}; known: {', '.join(FORMATS)}")


def read_record(ref: RecordRef):  # -> motionlm.scene.Scene
    """Decode one record into a validated Scene (RealDataError names the file / record)."""
    if ref.format == "womd":
        from motionlm.realdata.womd import read_womd_record

        return read_womd_record(ref)
    if ref.format == "av2":
        from motionlm.realdata.av2 import read_av2_record

        return read_av2_record(ref)
    raise RealDataError(f"unknown real-data format {ref.format!r}; known: {', '.join(FORMATS)}")
