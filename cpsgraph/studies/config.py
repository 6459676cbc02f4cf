"""Experiment configs: one tagged union on ``kind`` and one rule for the paths they name.

``kind: mapping`` (the default when ``kind`` is absent) | ``kilometre`` | ``compare``.  A path inside
a config (``scene_file``, ``experiment``) is relative to the folder of the file that names it; an
absolute path is taken as given.  No other folder is searched: library code never guesses where the
repository is.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

from pydantic import Field, TypeAdapter, ValidationError

from cpsgraph.config import format_validation_error, read_yaml
from cpsgraph.errors import ConfigError

if TYPE_CHECKING:
    from cpsgraph.studies.compare import CompareConfig
    from cpsgraph.studies.kilometre import KilometreConfig
    from cpsgraph.studies.mapping_run import MappingExperimentConfig

KINDS = ("mapping", "kilometre", "compare")
DEFAULT_KIND = "mapping"


def resolve_config_path(value: str | os.PathLike[str], config_path: Path | None, field: str) -> Path:
    """``value`` relative to the folder of ``config_path`` (the current folder for a config held in
    memory); one :class:`ConfigError` line naming the field if the file is not there."""
    path = Path(value)
    if not path.is_absolute():
        path = (config_path.parent if config_path is not None else Path.cwd()) / path
    if not path.is_file():
        where = "" if Path(value).is_absolute() else " (relative to the config's folder)"
        raise ConfigError(f"{config_path or '<config>'}: {field}: {path} not found{where}")
    return path


# The keys of a config that name another file the command then reads, each relative to the folder of
# the file holding it: a mapping experiment's scene, a comparison's experiment, a plan's model
# experiment, a scene's mesh (``scene.mesh.file``).
_REFERENCE_KEYS = (("scene_file",), ("experiment",), ("like_experiment",), ("scene", "mesh", "file"))
_YAML_SUFFIXES = (".yaml", ".yml")


def _reference(data: dict[str, Any], keys: tuple[str, ...]) -> str | None:
    value: Any = data
    for key in keys:
        value = value.get(key) if isinstance(value, dict) else None
    return value if isinstance(value, str) else None


def config_inputs(path: str | os.PathLike[str], overrides: dict[str, Any] | None = None) -> list[Path]:
    """Every file a YAML config makes a command read: itself, and the files it names, recursively
    (experiment -> scene file -> mesh).  ``overrides``: a comparison's, merged into its experiment.

    A file that cannot be read or parsed is listed alone: the command's own loader names its fault."""
    found: list[Path] = []
    pending: list[tuple[Path, dict[str, Any] | None]] = [(Path(path), overrides)]
    while pending:
        source, merge = pending.pop()
        if source in found:  # a config naming itself (or a cycle) is read once
            continue
        found.append(source)
        if source.suffix.lower() not in _YAML_SUFFIXES or not source.is_file():
            continue
        try:
            data = {**read_yaml(source), **(merge or {})}
        except ConfigError:
            continue
        for keys in _REFERENCE_KEYS:
            value = _reference(data, keys)
            if value is not None:
                sub = data.get("overrides") if keys == ("experiment",) else None
                pending.append((source.parent / value, sub if isinstance(sub, dict) else None))
    return found


def command_inputs(*given: str | os.PathLike[str] | None) -> list[Path]:
    """What a command reads, for :func:`cpsgraph.io.atomic.prepare_output` to protect: a folder (a log,
    a campaign: every file inside it) as itself, a YAML config with everything it names
    (:func:`config_inputs`), any other file as itself.  ``None`` (an option not given) is skipped."""
    inputs: list[Path] = []
    for path in given:
        if path is None:
            continue
        inputs += [p for p in config_inputs(path) if p not in inputs]
    return inputs


# Keys only a planner config (cpsgraph/studies/planner/config.py: PlanConfig) has: such a file given to
# ``cpsgraph run`` was told "scene_file: Field required (and 4 more)".
_PLANNER_KEYS = frozenset(
    {"like_experiment", "start", "objective", "robots", "surfaces", "target_spacing_m", "station_grid_m"}
)


def experiment_kind(data: dict[str, Any], source: str) -> str:
    if "kind" not in data and "scene_file" not in data and _PLANNER_KEYS & set(data):
        raise ConfigError(
            f"{source}: a planner config (PLAN.yaml): run it with `cpsgraph plan SCENE --config {source}` "
            "(then `cpsgraph run OUT/plan.yaml` runs the plan)"
        )
    kind = data.get("kind", DEFAULT_KIND)
    if kind not in KINDS:
        raise ConfigError(f"{source}: kind: unknown experiment kind {kind!r} ({' | '.join(KINDS)})")
    return str(kind)


def _experiment_adapter() -> TypeAdapter:
    from cpsgraph.studies.compare import CompareConfig
    from cpsgraph.studies.kilometre import KilometreConfig
    from cpsgraph.studies.mapping_run import MappingExperimentConfig

    union = Annotated[MappingExperimentConfig | KilometreConfig | CompareConfig, Field(discriminator="kind")]
    return TypeAdapter(union)


def validate_experiment(
    data: dict[str, Any], source: str = "<config>"
) -> MappingExperimentConfig | KilometreConfig | CompareConfig:
    """Any experiment config, validated once into its typed model (the tagged union on ``kind``)."""
    experiment_kind(data, source)
    try:
        return _experiment_adapter().validate_python({"kind": DEFAULT_KIND, **data})
    except ValidationError as exc:
        raise ConfigError(format_validation_error(source, exc)) from None


def load_experiment(path: str | os.PathLike[str]) -> MappingExperimentConfig | KilometreConfig | CompareConfig:
    return validate_experiment(read_yaml(path), str(path))
