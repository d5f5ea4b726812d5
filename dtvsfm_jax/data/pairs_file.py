"""SuperGlue-style pairs files, and resizing an image together with its intrinsics.

One pair a line, whitespace separated, 38 fields::

    name0 name1 rot0 rot1 K0(9) K1(9) T_0to1(16)

``name0``/``name1`` are image paths relative to the dataset root (image 0 is the
reference, image 1 the source), ``rot0``/``rot1`` EXIF rotation flags (integers), ``K0``,
``K1`` the 3x3 intrinsics row-major for the images at their stored resolution, and
``T_0to1`` the 4x4 row-major transform with ``X_1 = R X_0 + t``. Blank lines are
skipped. :func:`write_pairs` prints every number with 17 significant digits, so float64
values survive a write and read unchanged.

Resizing an image to ``(W', H')`` scales row 0 of its ``K`` by ``W'/W`` and row 1 by
``H'/H`` (:func:`dtvsfm_jax.geometry.scale_intrinsics`).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np

from dtvsfm_jax.errors import InputError
from dtvsfm_jax.geometry import scale_intrinsics

#: Fields of one line: two names, two rotation flags, 9 + 9 + 16 numbers.
FIELDS_PER_LINE = 38


@dataclasses.dataclass(frozen=True, eq=False)
class PairRecord:
    """One line of a pairs file; ``K0``, ``K1`` (3, 3) and ``T_0to1`` (4, 4) float64."""

    name0: str
    name1: str
    rot0: int
    rot1: int
    K0: np.ndarray
    K1: np.ndarray
    T_0to1: np.ndarray


def _parse_line(fields: list[str], where: str) -> PairRecord:
    if len(fields) != FIELDS_PER_LINE:
        raise InputError(f"{where}: expected {FIELDS_PER_LINE} fields "
                         f"(name0 name1 rot0 rot1 K0(9) K1(9) T_0to1(16)), got {len(fields)}")
    try:
        rot0, rot1 = int(fields[2]), int(fields[3])
        numbers = np.array([float(x) for x in fields[4:]], np.float64)
    except ValueError as error:
        raise InputError(f"{where}: {error}") from None
    if not np.all(np.isfinite(numbers)):
        raise InputError(f"{where}: non-finite value in K0, K1 or T_0to1")
    return PairRecord(name0=fields[0], name1=fields[1], rot0=rot0, rot1=rot1, K0=numbers[:9].reshape(3, 3),
                      K1=numbers[9:18].reshape(3, 3), T_0to1=numbers[18:].reshape(4, 4))


def read_pairs(path) -> list[PairRecord]:
    """All pairs of a pairs file; a malformed line raises :class:`InputError` naming file and line."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as error:
        raise InputError(f"cannot read pairs file {path}: {error.strerror}") from None
    records = []
    for number, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if fields:
            records.append(_parse_line(fields, f"{path}, line {number}"))
    return records


def _numbers(array: np.ndarray) -> str:
    return " ".join(f"{x:.17g}" for x in np.asarray(array, np.float64).ravel())


def write_pairs(path, records) -> None:
    """Write ``records`` (:class:`PairRecord`) as a pairs file, one line each."""
    lines = []
    for record in records:
        for name in (record.name0, record.name1):
            if not name or any(c.isspace() for c in name):
                raise InputError(f"write_pairs({path}): image names must be non-empty without spaces, got {name!r}")
        lines.append(f"{record.name0} {record.name1} {int(record.rot0)} {int(record.rot1)} "
                     f"{_numbers(record.K0)} {_numbers(record.K1)} {_numbers(record.T_0to1)}\n")
    try:
        Path(path).write_text("".join(lines))
    except OSError as error:
        raise InputError(f"cannot write pairs file {path}: {error.strerror}") from None


def resize_with_intrinsics(image: np.ndarray, K: np.ndarray, size: tuple[int, int]):
    """``image`` resized to ``size = (W', H')`` and its ``K`` scaled to match.

    Area averaging when shrinking, bilinear when enlarging. Returns ``(image, K')``
    (``K' = None`` for ``K = None``: an image whose intrinsics are to be estimated).
    """
    height, width = image.shape[:2]
    new_width, new_height = int(size[0]), int(size[1])
    if new_width < 1 or new_height < 1:
        raise InputError(f"resize size must be positive, got {size}")
    shrinking = new_width * new_height < width * height
    interpolation = cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR
    resized = cv2.resize(image, (new_width, new_height), interpolation=interpolation)
    if K is None:
        return resized, None
    return resized, scale_intrinsics(np.asarray(K, np.float64), (width, height), (new_width, new_height))
