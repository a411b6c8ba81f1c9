"""Config models and loading. See :func:`load_config`."""

from framework.config.base import PluginSpec, StrictModel
from framework.config.device import DeviceSpec, JointSpec
from framework.config.errors import ConfigError, ConfigIssue
from framework.config.loader import (
    apply_overrides,
    find_data_file,
    load_config,
    load_data_file,
    validate_plugins,
)
from framework.config.models import ControllerSlot, RunConfig
from framework.config.subject import SubjectSpec

__all__ = [
    "ConfigError",
    "ConfigIssue",
    "ControllerSlot",
    "DeviceSpec",
    "JointSpec",
    "PluginSpec",
    "RunConfig",
    "StrictModel",
    "SubjectSpec",
    "apply_overrides",
    "find_data_file",
    "load_config",
    "load_data_file",
    "validate_plugins",
]
