"""OptiTrack Motive CSV exports (format 1.2x) -> rigid-body ground truth.

A Motive CSV starts with a metadata row (``Format Version,1.21,...,Rotation Type,
Quaternion,Length Units,Meters,...``), then four header rows above the column row:
asset type (``Rigid Body``, ``Rigid Body Marker``, ``Marker``...), asset name, asset ID,
property (``Rotation``, ``Position``, ``Error Per Marker``...), then ``Frame,Time,X,Y,Z,W,...``.
Motive 2.x puts ``Type``/``Name``/``ID`` in the second column of those rows; both work.

Rotation is a quaternion in the order X, Y, Z, W, or Euler angles in degrees for the
``Rotation Type`` ``XYZ``, ``ZYX``, ... (read as intrinsic rotations in that order; pass
``euler_intrinsic=False`` for extrinsic). Lengths are converted to metres. Poses stay in
Motive's frame (y up by default); the fixed alignment to the world (thesis 2.4.3) is a
parameter, default :data:`bench.frames.R_WORLD_MOCAP_YUP`. Frames where the body was not
tracked (empty cells) are dropped and reported.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from bench.errors import LogError
from bench.frames import R_WORLD_MOCAP_YUP
from bench.importers.common import ImportReport, Table

_UNITS_M = {"meters": 1.0, "centimeters": 0.01, "millimeters": 0.001}
_EULER = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")


@dataclass
class MotiveTake:
    """One rigid body of a Motive export.

    Attributes:
        table: ``t_ns (K,)`` (take time + ``t0_ns``) and values ``(K, 7)``: position in
            metres then ``q_wxyz``, mocap frame.
        body: rigid-body name; ``bodies``: every rigid body in the file.
        rate_hz: export frame rate; ``R_world_mocap``: ``(3, 3)`` alignment to use.
        header: the metadata row as a dict.
    """

    table: Table
    body: str
    bodies: list[str]
    rate_hz: float
    R_world_mocap: np.ndarray
    header: dict[str, str]
    report: ImportReport = field(default_factory=ImportReport)


def read_motive_csv(path: str | Path, *, body: str | None = None, t0_ns: int = 0,
                    R_world_mocap: np.ndarray = R_WORLD_MOCAP_YUP,
                    euler_intrinsic: bool = True,
                    report: ImportReport | None = None) -> MotiveTake:
    """Read rigid body ``body`` (the only one if None) from a Motive CSV export.

    Raises:
        LogError: not a Motive CSV, unknown body/units/rotation type, malformed rows.
    """
    p = Path(path)
    rep = report if report is not None else ImportReport()
    if not p.is_file():
        raise LogError(f"{p}: Motive CSV not found")
    try:
        with open(p, newline="", encoding="utf-8-sig") as f:
            lines = [f.readline() for _ in range(12)]
    except (OSError, UnicodeDecodeError) as exc:
        raise LogError(f"{p}: unreadable ({exc})") from exc
    head = [next(csv.reader([ln]), []) for ln in lines]
    meta_row = head[0] if head else []
    if not meta_row or meta_row[0].strip() != "Format Version":
        raise LogError(f"{p}: not a Motive CSV export (first cell must be 'Format Version')")
    meta = {meta_row[i].strip(): meta_row[i + 1].strip()
            for i in range(0, len(meta_row) - 1, 2)}
    col_row = next((i for i, r in enumerate(head) if r and r[0].strip() == "Frame"), None)
    if col_row is None or col_row < 4:
        raise LogError(f"{p}: no 'Frame,Time,...' column row after the 4 header rows "
                       "(export with the header enabled)")
    types, names, props, axes = (head[col_row - k] for k in (4, 3, 1, 0))
    ncol = len(axes)
    types, names, props = (r + [""] * (ncol - len(r)) for r in (types, names, props))

    bodies = list(dict.fromkeys(names[c] for c in range(2, ncol) if types[c] == "Rigid Body"))
    if not bodies:
        raise LogError(f"{p}: no rigid body in the export (only markers?)")
    if body is None:
        if len(bodies) > 1:
            raise LogError(f"{p}: {len(bodies)} rigid bodies ({', '.join(bodies)}); "
                           "choose one with --mocap-body")
        body = bodies[0]
    elif body not in bodies:
        raise LogError(f"{p}: no rigid body '{body}' (has: {', '.join(bodies)})")

    def cols(prop: str) -> dict[str, int]:
        return {axes[c].strip(): c for c in range(2, ncol)
                if types[c] == "Rigid Body" and names[c] == body and props[c] == prop}

    rot, pos = cols("Rotation"), cols("Position")
    rtype = meta.get("Rotation Type", "Quaternion")
    want_rot = ("X", "Y", "Z", "W") if rtype == "Quaternion" else ("X", "Y", "Z")
    if rtype != "Quaternion" and rtype not in _EULER:
        raise LogError(f"{p}: unknown Rotation Type {rtype!r} (Quaternion or {'/'.join(_EULER)})")
    for what, got, want in (("Rotation", rot, want_rot), ("Position", pos, ("X", "Y", "Z"))):
        if any(a not in got for a in want):
            raise LogError(f"{p}: rigid body '{body}' lacks {what} columns "
                           f"{','.join(want)} (found {','.join(got) or 'none'})")
    units = meta.get("Length Units")
    if units is None:
        rep.note(f"{p.name}: no Length Units in the header; assuming metres")
        units = "Meters"
    if units.lower() not in _UNITS_M:
        raise LogError(f"{p}: unknown Length Units {units!r} (Meters, Centimeters, Millimeters)")
    if meta.get("Coordinate Space", "Global") != "Global":
        raise LogError(f"{p}: Coordinate Space is {meta['Coordinate Space']!r}; export Global")

    use = [1] + [pos[a] for a in "XYZ"] + [rot[a] for a in want_rot]
    try:
        df = pd.read_csv(p, header=None, skiprows=col_row + 1, usecols=use, dtype=str,
                         skip_blank_lines=True, encoding="utf-8-sig")
    except (pd.errors.ParserError, ValueError) as exc:
        raise LogError(f"{p}: malformed data rows ({str(exc).splitlines()[0]})") from exc
    try:
        data = df[use].apply(pd.to_numeric).to_numpy(float)
    except ValueError as exc:
        raise LogError(f"{p}: non-numeric value in rigid body '{body}' ({exc})") from exc
    if np.isnan(data[:, 0]).any():
        row = int(np.argmax(np.isnan(data[:, 0]))) + col_row + 2
        raise LogError(f"{p}: line {row} has no Time value")
    lost = np.isnan(data[:, 1:]).any(axis=1)
    if lost.all():
        raise LogError(f"{p}: rigid body '{body}' is never tracked")
    if lost.any():
        rep.fix(f"{p.name}: dropped {int(lost.sum())} frames where '{body}' was not tracked")
        data = data[~lost]

    p_m = data[:, 1:4] * _UNITS_M[units.lower()]
    if rtype == "Quaternion":
        q_xyzw = data[:, 4:8]
        norm = np.linalg.norm(q_xyzw, axis=1)
        if (np.abs(norm - 1) > 1e-2).any():
            raise LogError(f"{p}: quaternion of '{body}' is not unit norm "
                           f"(row {int(np.argmax(np.abs(norm - 1))) + 1})")
        R = Rotation.from_quat(q_xyzw / norm[:, None])
    else:
        # Columns are angles about X, Y, Z; the type names the order they are applied.
        ang = {a: data[:, 4 + i] for i, a in enumerate("XYZ")}
        seq = rtype if euler_intrinsic else rtype.lower()
        R = Rotation.from_euler(seq, np.column_stack([ang[a] for a in rtype]), degrees=True)
    q_wxyz = R.as_quat()[:, [3, 0, 1, 2]]
    t_ns = np.int64(t0_ns) + np.round(data[:, 0] * 1e9).astype(np.int64)
    try:
        rate = float(meta.get("Export Frame Rate", meta.get("Capture Frame Rate", "nan")))
    except ValueError:
        rate = float("nan")
    return MotiveTake(Table(t_ns, np.hstack([p_m, q_wxyz])), body, bodies, rate,
                      np.asarray(R_world_mocap, float), meta, rep)
