"""Issue 19's cases that had no test of their own: a far point in a mapped scan is dropped and counted
in summary.json; compare's and the notebook's error-growth plots keep stop 0 off their log axes and
label the stops with whole numbers; KISS-ICP's per-scan rejections are counted in a trial's result,
not logged."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest
from test_experiments import EXPERIMENTS, reduced_data

from cpsgraph.io.formats import read_ply, write_ply
from cpsgraph.io.laz import read_laz
from cpsgraph.pipeline import map_campaign
from cpsgraph.studies.mapping_run import run_mapping

REPO = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------- max_range_m in the map


@pytest.fixture(scope="module")
def simulated(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("map_cases")
    run_mapping(reduced_data("indoor_hall", 3), EXPERIMENTS / "indoor_hall.yaml", root / "run", progress=False)
    return root / "run"


def test_points_beyond_max_range_are_dropped_from_the_map_and_counted(simulated: Path, tmp_path: Path) -> None:
    """The issue's case: a 250 m point in a scan was accepted.  Seven points 250 m out (beyond the
    LMS200's 80 m) added to one PLY scan: map.laz holds every point but those, summary.json counts 7."""
    campaign = tmp_path / "campaign"
    campaign.mkdir()
    for part in ("log", "scans", "rig.yaml", "campaign.yaml"):
        (shutil.copytree if (simulated / part).is_dir() else shutil.copy)(simulated / part, campaign / part)
    scan = sorted((campaign / "scans").glob("*.ply"))[1]
    points = read_ply(scan)
    far = np.column_stack([np.full(7, 250.0), np.linspace(-3, 3, 7), np.zeros(7)])
    write_ply(scan, np.vstack([points[:100], far, points[100:]]))
    map_campaign(campaign, tmp_path / "map", progress=False)
    summary = json.loads((tmp_path / "map" / "summary.json").read_text())
    assert summary["points_beyond_max_range"] == 7
    n_scan_points = sum(len(read_ply(p)) for p in sorted((campaign / "scans").glob("*.ply")))
    laz = read_laz(tmp_path / "map" / "map.laz")
    assert len(laz.points_xyz) == n_scan_points - 7
    # the dropped points are the far ones: none of the map lies 100 m from the stops
    assert np.max(np.linalg.norm(laz.points_xyz[:, :2] - laz.points_xyz[:, :2].mean(axis=0), axis=1)) < 100.0


# ----------------------------------------------------------------------------- error-growth plots


def _growth_trials() -> list[dict]:
    """Two methods, two trials, six stops; stop 0 is the control (1e-24 of rounding, as solved)."""
    errors = {"cps": [1e-24, 0.002, 0.004, 0.005, 0.007, 0.009], "dead_reckoning": [0.0, 0.02, 0.05, 0.08, 0.1, 0.2]}
    return [{"methods": {m: {"errors_m": list(np.multiply(e, f))} for m, e in errors.items()}} for f in (1.0, 1.5)]


def _check_growth_axis(ax: object) -> None:
    low, high = ax.get_ylim()  # type: ignore[attr-defined]
    assert ax.get_yscale() == "log"  # type: ignore[attr-defined]
    assert 1e-4 < low < 0.002 and high > 0.2  # the data's decades, not down to 1e-24
    for line in ax.get_lines():  # type: ignore[attr-defined]
        assert 0 not in line.get_xdata() and np.all(np.asarray(line.get_ydata()) > 1e-6)
    ticks = [t for t in ax.get_xticks() if ax.get_xlim()[0] <= t <= ax.get_xlim()[1]]  # type: ignore[attr-defined]
    assert ticks and all(float(t).is_integer() for t in ticks)  # stops are whole numbers


def test_compare_error_growth_plot_has_no_zero_on_its_log_axis(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import matplotlib.figure

    from cpsgraph.studies import compare

    saved: dict[str, matplotlib.figure.Figure] = {}
    real_savefig = matplotlib.figure.Figure.savefig

    def keep(self: matplotlib.figure.Figure, path: object, *args: object, **kwargs: object) -> None:
        saved[Path(str(path)).name] = self
        real_savefig(self, path, *args, **kwargs)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", keep)
    stat = {"mean": 0.01, "std": 0.001}
    summary = {
        m: dict.fromkeys(("final_error_percent", "ate_rmse_m", "map_accuracy_rms_m"), stat)
        for m in ("cps", "dead_reckoning")
    }
    compare._plots(_growth_trials(), summary, tmp_path)
    assert (tmp_path / "error_growth_by_method.png").is_file()
    _check_growth_axis(saved["error_growth_by_method.png"].axes[0])


def test_notebook_error_growth_cell_has_no_zero_on_its_log_axis() -> None:
    """The notebook's own cell, run on the same trials (its data loading is the compare test's)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import nbformat

    notebook = nbformat.read(REPO / "notebooks" / "cps_vs_icp.ipynb", as_version=4)
    cells = [
        c.source
        for c in notebook.cells
        if c.cell_type == "code" and "errors_m" in c.source and "set_yscale" in c.source
    ]
    assert len(cells) == 1
    runs = {"indoor_small": ({"cps": {}, "dead_reckoning": {}, "_meta": {}}, _growth_trials())}
    scope: dict[str, object] = {"np": np, "plt": plt, "runs": runs}
    exec(compile(cells[0], "cps_vs_icp.ipynb", "exec"), scope)  # noqa: S102 - the repository's notebook
    _check_growth_axis(scope["axes"][0][0])  # type: ignore[index]
    plt.close("all")


# ----------------------------------------------------------------------------- KISS-ICP warnings


def test_a_trial_counts_kiss_icp_rejections_instead_of_logging_them(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """The issue's 14 warnings for 3 trials: the trial's own logger lines are counted into its result
    (what the worker process returns) and only other warnings pass."""
    from cpsgraph.studies import compare

    def noisy_trial(job: object) -> dict:
        icp_logger = logging.getLogger("cpsgraph.registration.icp")
        for k in range(6):
            icp_logger.warning("KISS-ICP scan %d rejected (%s): keeping the odometry prior", k, "fitness 0.2")
        icp_logger.warning("ICP: something else")
        return {"seed": 3}

    monkeypatch.setattr(compare, "run_trial", noisy_trial)
    with caplog.at_level(logging.WARNING, logger="cpsgraph.registration.icp"):
        result = compare.run_trial_quietly(None)  # type: ignore[arg-type]
    assert result == {"seed": 3, compare.KISS_REJECTED_KEY: 6}
    assert [r.getMessage() for r in caplog.records] == ["ICP: something else"]
    assert logging.getLogger("cpsgraph.registration.icp").filters == []  # removed again
