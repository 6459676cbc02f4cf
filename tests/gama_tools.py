"""GNU Gama helpers for the tests: locate (build) the real gama-local, read its XML results, and the
degrees of freedom and sigma0 of a solved graph.  Gama is GPL: it is run as a separate program,
never linked or copied.  The tests that run it take the binary from ``GAMA_LOCAL`` (a path) or from
``gama-local`` on PATH (GNU Gama 2.03 built from its source: ``./configure && make``), and skip with
one line where there is none."""

from __future__ import annotations

import math
import os
import re
import shutil
import subprocess
import xml.etree.ElementTree as ET
from functools import cache
from pathlib import Path

import numpy as np
import pytest

NS = "{http://www.gnu.org/software/gama/gama-local-adjustment}"
AXES = {"n": (0.0, 1.0), "s": (0.0, -1.0), "e": (1.0, 0.0), "w": (-1.0, 0.0)}
# A prior of sigma >= 1 km is no equation (the importer's stand-in for "adjusted"): whitened rows below this.
VOID_WHITENED = 1e-3


@cache
def gama_local() -> Path | None:
    """The gama-local binary: ``GAMA_LOCAL``, else ``gama-local`` on PATH, else None."""
    given = os.environ.get("GAMA_LOCAL")
    if given:
        if not Path(given).is_file():
            pytest.fail(f"GAMA_LOCAL={given}: no such file")
        return Path(given)
    found = shutil.which("gama-local")
    return Path(found) if found else None


def require_gama_local() -> Path:
    binary = gama_local()
    if binary is None:
        pytest.skip("GNU Gama not available (set GAMA_LOCAL or put gama-local on PATH): the real gama-local is not run")
    return binary


def run_gama_local(network: Path, out_xml: Path) -> dict:
    """Adjust ``network`` with the real gama-local; its results (:func:`read_results`)."""
    done = subprocess.run(
        [str(require_gama_local()), str(network), "--xml", str(out_xml)],
        capture_output=True,
        text=True,
        check=False,
        timeout=120,
    )
    assert out_xml.is_file(), f"gama-local wrote no result (exit {done.returncode}): {done.stderr.strip()}"
    return read_results(out_xml)


def read_results(path: Path) -> dict:
    """Gama's adjustment: ENU coordinates of adjusted points (x, y: None when Gama adjusts z only;
    z: None in 2-D), their sigmas (scaled to the a priori sigma0 as cpsgraph's are), dof, sigma0."""
    root = ET.parse(path).getroot()
    axes = root.find(f"{NS}network-general-parameters").get("axes-xy")
    ax, ay = np.array(AXES[axes[0]]), np.array(AXES[axes[1]])
    summary = root.find(f"{NS}network-processing-summary")
    sd = summary.find(f"{NS}standard-deviation")
    apriori, aposteriori = float(sd.find(f"{NS}apriori").text), float(sd.find(f"{NS}aposteriori").text)
    used = aposteriori if sd.find(f"{NS}used").text == "aposteriori" else apriori
    scale = apriori / used if used > 0 else 1.0  # Gama prints sigmas with the sigma0 it used
    coordinates = root.find(f"{NS}coordinates")
    variances = _cov_diagonal(coordinates.find(f"{NS}cov-mat"))
    points: dict[str, dict] = {}
    k = 0
    for p in coordinates.find(f"{NS}adjusted"):
        values = {c.tag.replace(NS, "").lower(): float(c.text) for c in p if c.tag != f"{NS}id"}
        entry: dict = {"xy": None, "z": None, "sigma_xy": None, "sigma_z": None}
        if "x" in values:
            entry["xy"] = values["x"] * ax + values["y"] * ay
            sx, sy = (1e-3 * scale * math.sqrt(v) for v in variances[k : k + 2])
            entry["sigma_xy"] = np.abs(sx * ax + sy * ay)
            k += 2
        if "z" in values:
            entry["z"], entry["sigma_z"] = values["z"], 1e-3 * scale * math.sqrt(variances[k])
            k += 1
        points[p.find(f"{NS}id").text] = entry
    equations = summary.find(f"{NS}project-equations")
    return {
        "points": points,
        "dof": int(equations.find(f"{NS}degrees-of-freedom").text),
        "sigma0": aposteriori / apriori,
    }


def _cov_diagonal(cov: ET.Element) -> list[float]:
    dim, band = int(cov.find(f"{NS}dim").text), int(cov.find(f"{NS}band").text)
    values = [float(f.text) for f in cov.findall(f"{NS}flt")]
    diagonal, k = [], 0
    for i in range(dim):  # upper band by rows: row i holds min(band, dim - 1 - i) + 1 values
        diagonal.append(values[k])
        k += min(band, dim - 1 - i) + 1
    return diagonal


def dof_and_sigma0(solution: object) -> tuple[int, float]:
    """dof = equations - unknowns of the solved graph (ties and pins add as many equations as
    unknowns; priors of sigma >= 1 km are no equation); sigma0 = sqrt(v'Pv / dof) (0 at dof 0)."""
    graph, values = solution.built.graph, solution.values
    A, _ = graph.linearize(values).jacobian()
    void = int(np.sum(np.abs(A).max(axis=1) < VOID_WHITENED))
    dof = A.shape[0] - void - A.shape[1]
    return dof, math.sqrt(2.0 * graph.error(values) / dof) if dof > 0 else 0.0


def compare(solution: object, gama: dict, names: list[str] | None = None) -> dict[str, float]:
    """Largest coordinate difference (m) and relative sigma difference over Gama's adjusted points."""
    worst_m, worst_sigma = 0.0, 0.0
    for name in names or list(gama["points"]):
        g = gama["points"][name]
        p = solution.position(name)
        sigma = np.sqrt(np.diag(solution.covariance(name)))[:3]
        if g["xy"] is not None:
            worst_m = max(worst_m, float(np.abs(p[:2] - g["xy"]).max()))
            worst_sigma = max(worst_sigma, float(np.abs(sigma[:2] / g["sigma_xy"] - 1).max()))
        if g["z"] is not None:
            worst_m = max(worst_m, abs(float(p[2]) - g["z"]))
            worst_sigma = max(worst_sigma, abs(float(sigma[2]) / g["sigma_z"] - 1))
    return {"coordinates_m": worst_m, "sigma_rel": worst_sigma}


def with_approximate_coordinates(network_text: str, result_xml: Path) -> str:
    """The network with Gama's adjusted coordinates (its own x, y, z, from ``result_xml``) written
    over the ``<point>`` coordinates it gives: gama-local re-run from its own result."""
    adjusted: dict[str, dict[str, str]] = {}
    for p in ET.parse(result_xml).getroot().find(f"{NS}coordinates").find(f"{NS}adjusted"):
        values = {c.tag.replace(NS, "").lower(): c.text.strip() for c in p if c.tag != f"{NS}id"}
        adjusted[p.find(f"{NS}id").text.strip()] = values

    def rewrite(match: re.Match) -> str:
        tag = match.group(0)
        name = re.search(r'\bid="([^"]+)"', tag).group(1)
        for axis, value in adjusted.get(name, {}).items():
            if re.search(rf'\b{axis}="', tag):
                tag = re.sub(rf'\b{axis}="[^"]*"', f'{axis}="{value}"', tag)
            else:
                tag = tag.replace(f'id="{name}"', f'id="{name}" {axis}="{value}"')
        return tag

    return re.sub(r"<point\b[^>]*/>", rewrite, network_text)


def gama_approximate_coordinates(network: Path, out_text: Path) -> dict[str, dict[str, float]]:
    """gama-local's own approximate coordinates of the points it adjusts (its text output run with
    ``--iterations 0``: the "approximate value" column, Gama's x, y, z as in the file)."""
    subprocess.run(
        [str(require_gama_local()), str(network), "--iterations", "0", "--text", str(out_text)],
        capture_output=True,
        check=False,
        timeout=120,
    )
    table = out_text.read_text().split("Adjusted coordinates\n", 1)[1].split("Adjusted orientation", 1)[0]
    points: dict[str, dict[str, float]] = {}
    current = None
    for line in table.splitlines():
        if re.fullmatch(r"\s{10,}(\S+)\s*", line):
            current = line.strip()
        elif (m := re.match(r"\s*\d+\s+([xyzXYZ])\s\*?\s*(-?\d+\.\d+)", line)) and current:
            points.setdefault(current, {})[m.group(1).lower()] = float(m.group(2))
    return points
