"""YAML -> validated :class:`RunConfig`, with ``--set`` overrides, file
references, line numbers in errors, and the second (plugin) validation phase."""

from __future__ import annotations

import copy
import hashlib
from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel, ValidationError

from framework.config.device import DeviceSpec
from framework.config.errors import ConfigError, ConfigIssue
from framework.config.models import RunConfig
from framework.config.subject import SubjectSpec

ModelT = TypeVar("ModelT", bound=BaseModel)
LineMap = dict[tuple[str, ...], int]

#: Keys whose string value names a data file (resolved like ``devices/<name>.yaml``).
_REFERENCES: dict[str, tuple[str, type[BaseModel]]] = {
    "device": ("devices", DeviceSpec),
    "subject": ("subjects", SubjectSpec),
}


def _line_map(node: yaml.Node, prefix: tuple[str, ...] = ()) -> LineMap:
    lines: LineMap = {prefix: node.start_mark.line + 1}
    if isinstance(node, yaml.MappingNode):
        for key_node, value_node in node.value:
            path = (*prefix, str(key_node.value))
            lines.update(_line_map(value_node, path))
            lines[path] = key_node.start_mark.line + 1
    elif isinstance(node, yaml.SequenceNode):
        for index, item in enumerate(node.value):
            lines.update(_line_map(item, (*prefix, str(index))))
    return lines


def read_yaml(path: Path) -> tuple[dict[str, Any], LineMap]:
    """Parse a YAML mapping and remember the line of every key."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError.single(str(path), "", f"cannot read file: {exc.strerror or exc}") from exc
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = mark.line + 1 if mark is not None else None
        problem = getattr(exc, "problem", None) or str(exc)
        raise ConfigError.single(str(path), "", f"YAML syntax error: {problem}", line) from exc
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError.single(str(path), "", f"expected a mapping at the top, got {type(data).__name__}", 1)
    return data, (_line_map(node) if node is not None else {})


def _nearest_line(lines: LineMap, loc: tuple[str, ...]) -> int | None:
    for end in range(len(loc), -1, -1):
        if loc[:end] in lines:
            return lines[loc[:end]]
    return None


def issues_from_validation(exc: ValidationError, file: str, lines: LineMap,
                           prefix: tuple[str, ...] = ()) -> list[ConfigIssue]:
    issues = []
    for error in exc.errors():
        loc = tuple(str(part) for part in error["loc"])
        full = (*prefix, *loc)
        reason = error["msg"]
        if error["type"] == "extra_forbidden":
            reason = "unknown key (not allowed here)"
        issues.append(ConfigIssue(file=file, path=".".join(full), reason=reason,
                                  line=_nearest_line(lines, full)))
    return issues


def validate_model(model: type[ModelT], data: Any, file: str, lines: LineMap | None = None,
                   prefix: tuple[str, ...] = ()) -> ModelT:
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(issues_from_validation(exc, file, lines or {}, prefix)) from exc


#: The project's own data files (devices, subjects, gaits, terrains, protocols).
PROJECT_CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def data_file_candidates(kind: str, value: str, base_dir: Path) -> list[Path]:
    """Where ``value`` may be, in order: the value as a path (absolute, or relative
    to the config's directory), ``<config dir>/<kind>/<name>.yaml``, then the
    project's ``configs/<kind>/<name>.yaml``. No other directory is searched: a file
    planted in a parent directory is never picked up."""
    name = value if value.endswith((".yaml", ".yml")) else f"{value}.yaml"
    return [(base_dir / value).expanduser(), base_dir / kind / name, PROJECT_CONFIGS / kind / name]


def find_data_file(kind: str, value: str, base_dir: Path) -> Path | None:
    """Resolve ``value`` (a path, or a bare name like ``ampro3``) for data ``kind``
    (see :func:`data_file_candidates` for where it looks)."""
    for candidate in data_file_candidates(kind, value, base_dir):
        if candidate.is_file():
            return candidate.resolve()
    return None


def data_file_ref(path: Path) -> dict[str, str]:
    """The resolved path and sha256 of a data file, for ``trial.json``."""
    return {"path": str(path), "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}


def load_data_file(kind: str, value: str, model: type[ModelT], base_dir: Path,
                   file: str = "", path: str = "", line: int | None = None) -> ModelT:
    """Load and validate a referenced data file (device, subject, terrain...)."""
    found = find_data_file(kind, value, base_dir)
    if found is None:
        looked = ", ".join(str(c) for c in data_file_candidates(kind, value, base_dir))
        raise ConfigError.single(file or str(base_dir), path,
                                 f"no {kind[:-1] if kind.endswith('s') else kind} file named '{value}' "
                                 f"(looked at {looked})", line)
    data, lines = read_yaml(found)
    return validate_model(model, data, str(found), lines)


def parse_override(text: str) -> tuple[list[str], Any]:
    if "=" not in text:
        raise ConfigError.single("--set", text, "expected dotted.path=value")
    key, raw = text.split("=", 1)
    parts = [p for p in key.strip().split(".")]
    if not all(parts):
        raise ConfigError.single("--set", key, "empty path component")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError as exc:
        raise ConfigError.single("--set", key, f"value is not valid YAML: {exc}") from exc
    return parts, value


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Return a copy of ``data`` with each ``dotted.path=value`` applied."""
    result = copy.deepcopy(data)
    for text in overrides:
        parts, value = parse_override(text)
        node: Any = result
        for depth, part in enumerate(parts[:-1]):
            child = node.get(part) if isinstance(node, dict) else None
            if child is None:
                child = {}
                node[part] = child
            if not isinstance(child, dict):
                raise ConfigError.single("--set", ".".join(parts[: depth + 1]),
                                         f"cannot set below a {type(child).__name__} value")
            node = child
        node[parts[-1]] = value
    return result


def load_config(path: str | Path, overrides: list[str] | None = None,
                check_plugins: bool = True) -> RunConfig:
    """Load, override, resolve references, validate (both phases).

    Raises :class:`ConfigError` naming file, field path, line and reason.
    """
    file = Path(path)
    data, lines = read_yaml(file)
    data = apply_overrides(data, overrides or [])
    base_dir = file.resolve().parent
    data_files: dict[str, dict[str, str]] = {}
    for key, (kind, model) in _REFERENCES.items():
        value = data.get(key)
        if isinstance(value, str):
            data[key] = load_data_file(kind, value, model, base_dir, str(file), key, lines.get((key,)))
            found_ref = find_data_file(kind, value, base_dir)
            if found_ref is not None:
                data_files[key] = data_file_ref(found_ref)
        elif isinstance(value, dict):
            data[key] = validate_model(model, value, str(file), lines, (key,))
    if isinstance(data.get("gait"), str):
        found = find_data_file("gaits", data["gait"], base_dir)
        if found is None:
            raise ConfigError.single(str(file), "gait", f"no gait file named '{data['gait']}'",
                                     lines.get(("gait",)))
        data["gait"] = str(found)
        data_files["gait"] = data_file_ref(found)
    terrain = (data.get("sim") or {}).get("terrain") if isinstance(data.get("sim"), dict) else None
    if isinstance(terrain, str):
        found_terrain = find_data_file("terrains", terrain, base_dir)
        if found_terrain is not None:
            data_files["terrain"] = data_file_ref(found_terrain)
    data["data_files"] = data_files
    data["source_file"] = str(file)
    data["base_dir"] = str(base_dir)
    config = validate_model(RunConfig, data, str(file), lines)
    if config.gait is not None:
        check_gait_range(config, str(file), lines.get(("gait",)))
    if check_plugins:
        from framework.registry import default_registry

        validate_plugins(config, default_registry(), lines)
    return config


#: tau samples a gait's curves are checked at (Bezier curves are smooth: between samples a
#: curve moves by far less than the limits' tolerance of interest)
GAIT_CHECK_POINTS = 1001


def check_gait_range(config: RunConfig, file: str, line: int | None = None) -> None:
    """Every curve of the run's gait stays within the device's joint range, or
    :class:`ConfigError` naming the curve, where it leaves and by how much. A gait that asks
    for a knee angle the device cannot reach passed validation and left the safety layer's
    joint-limit guard to fight the controller every step (the soft limits, the range less
    ``safety.joint_limit_margin_rad``, are the guard's business: gaits may touch them)."""
    import numpy as np

    from framework.gait import DOMAIN_KEYS, load_gait  # framework.gait imports this module

    assert config.gait is not None
    gait = load_gait(config.gait)
    tau = np.linspace(0.0, 1.0, GAIT_CHECK_POINTS)
    for (domain, joint), curve in gait.curves.items():
        spec = getattr(config.device.joints, joint)
        values = curve.values(tau)
        low, high = spec.position_min_rad, spec.position_max_rad
        bad = ~np.isfinite(values) | (values < low) | (values > high)
        if bad.any():
            i = int(np.argmax(bad))
            raise ConfigError.single(
                file, "gait", f"{config.gait}: the {DOMAIN_KEYS[domain]} {joint} curve reaches {values[i]:.3f} rad "
                f"at tau {tau[i]:.3f}, outside the device's {joint} range {low} .. {high} rad "
                f"({config.device.name})", line)


def validate_plugins(config: RunConfig, registry: Any, lines: LineMap | None = None) -> None:
    """Second phase: every plugin ``type`` resolves and its ``params`` fit its ``Config``."""
    lines = lines or {}
    issues: list[ConfigIssue] = []
    file = config.source_file

    def check(group: str, prefix: tuple[str, ...], type_name: str, params: dict[str, Any]) -> None:
        try:
            plugin = registry.load(group, type_name)
        except Exception as exc:  # a registry error names the plugin and the cause
            issues.append(ConfigIssue(file, ".".join((*prefix, "type")), str(exc),
                                      _nearest_line(lines, (*prefix, "type"))))
            return
        model = getattr(plugin, "Config", None)
        if model is None:
            return
        try:
            model.model_validate(params)
        except ValidationError as exc:
            issues.extend(issues_from_validation(exc, file, lines, (*prefix, "params")))

    for slot_name, slot in config.controllers.slots.items():
        base = ("controllers", slot_name)
        check("prosthesis.controllers", base, slot.type, dict(slot.params))
        if slot.fallback is not None:
            check("prosthesis.controllers", (*base, "fallback"), slot.fallback.type, slot.fallback.params)
        for index, alt in enumerate(slot.alternatives):
            check("prosthesis.controllers", (*base, "alternatives", str(index)), alt.type, alt.params)
    for device_name, spec in config.hal.devices.items():
        check("prosthesis.devices", ("hal", "devices", device_name), spec.type, spec.params)
    try:
        registry.load("prosthesis.hal_modes", config.hal.mode)
    except Exception as exc:
        issues.append(ConfigIssue(file, "hal.mode", str(exc), _nearest_line(lines, ("hal", "mode"))))
    if issues:
        raise ConfigError(issues)


def run_config_schema() -> dict[str, Any]:
    return RunConfig.model_json_schema()
