"""The gama-local XML plumbing the importer (gama.py), the exporter (gama_export.py) and the kinds'
Gama codecs (gama_kinds.py) share: element names without their namespace, numbers and angles read
with one-line errors, and ``<cov-mat>`` read and written.

Units (Gama's input manual): angles in gon (sigmas in cc = 1e-4 gon) or ``d-m-s`` strings (sigmas in
arcseconds); distances in m (sigmas in mm); a ``<cov-mat>`` in the squares and products of the
sigmas' units (mm^2, cc^2, mm cc ...), its upper band by rows.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from cpsgraph.errors import LogFormatError

CC_TO_RAD = math.pi / 2e6  # 1 cc = 1e-4 gon
GON_TO_RAD = math.pi / 200.0
RAD_TO_GON = 200.0 / math.pi
RAD_TO_CC = 2e6 / math.pi


def tag(element: ET.Element) -> str:
    """The element's name without its namespace."""
    return element.tag.rsplit("}", 1)[-1]


def angle_rad(path: Path, text: str, what: str) -> tuple[float, bool]:
    """(value in rad, is_dms) of a gon number or a ``[-]d-m-s`` string."""
    t = text.strip()
    sign = -1.0 if t.startswith("-") else 1.0
    body = t.lstrip("+-")
    if "-" in body:
        parts = body.split("-")
        try:
            d, m, s = (float(p) for p in parts)
        except ValueError:
            raise LogFormatError(f"{path}: {what}: not a d-m-s angle: {text!r}") from None
        return sign * math.radians(d + m / 60.0 + s / 3600.0), True
    try:
        return float(t) * GON_TO_RAD, False
    except ValueError:
        raise LogFormatError(f"{path}: {what}: not an angle: {text!r}") from None


def number(path: Path, element: ET.Element, name: str, what: str, default: float | None = None) -> float | None:
    """The attribute ``name`` as a finite number (``default`` when absent)."""
    text = element.get(name)
    if text is None:
        return default
    try:
        value = float(text)
    except ValueError:
        raise LogFormatError(f"{path}: {what}: {name}={text!r} is not a number") from None
    if not math.isfinite(value):
        raise LogFormatError(f"{path}: {what}: {name}={text!r} is not finite")
    return value


def read_cov_mat(path: Path, element: ET.Element, dim: int, scale: float, what: str) -> np.ndarray:
    """A ``<cov-mat dim band>`` (upper band by rows) as a full matrix times ``scale``."""
    given_dim, band = (number(path, element, a, what) for a in ("dim", "band"))
    if given_dim != dim or band is None or not 0 <= band < dim:
        raise LogFormatError(f"{path}: {what}: cov-mat dim={given_dim} band={band} for {dim} observations")
    try:
        values = [float(v) for v in (element.text or "").split()]
    except ValueError:
        raise LogFormatError(f"{path}: {what}: cov-mat holds a value that is not a number") from None
    expected = sum(min(int(band), dim - 1 - i) + 1 for i in range(dim))
    if len(values) != expected:
        raise LogFormatError(f"{path}: {what}: cov-mat has {len(values)} values, dim/band need {expected}")
    C, k = np.zeros((dim, dim)), 0
    for i in range(dim):
        for j in range(i, i + min(int(band), dim - 1 - i) + 1):
            C[i, j] = C[j, i] = values[k]
            k += 1
    if np.linalg.eigvalsh(C)[0] <= 0:
        raise LogFormatError(f"{path}: {what}: cov-mat is not positive definite")
    return C * scale


def write_cov_mat(parent: ET.Element, C: np.ndarray, scale: float) -> None:
    """A full upper band (band = dim - 1) by rows, times ``scale`` (SI -> Gama's units)."""
    n = len(C)
    text = "\n".join(" ".join(repr(float(C[i, j] * scale)) for j in range(i, n)) for i in range(n))
    ET.SubElement(parent, "cov-mat", {"dim": str(n), "band": str(n - 1)}).text = "\n" + text + "\n"


def children(element: ET.Element, name: str) -> tuple[list[ET.Element], ET.Element | None]:
    """The children named ``name`` and the ``<cov-mat>``, if any."""
    items = [e for e in element if tag(e) == name]
    cov = next((e for e in element if tag(e) == "cov-mat"), None)
    return items, cov
