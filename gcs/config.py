"""Command-line and TOML configuration shared by ``gcs simulate``, ``sweep``, ``fly`` and ``demo``.

A TOML file (``--config FILE``) may hold any of these tables; command-line
options override it::

    [controller]            # scheme, tau, k (one value or 8), b, c, yaw_mode, max_tilt_deg
    [simulation]            # duration, dt, control_rate_hz, mass_error, noise_pos, ...
    [vehicle]               # mass_kg, ixx, iyy, izz, gravity_m_s2, max_thrust_n, max_torque_nm
    [onboard]               # kp_roll, kd_roll, kp_pitch, kd_pitch, kp_yaw, kd_yaw
    [measurement]           # measurement-model overrides by SITL name: SIM_GPS1_HZ = 10, ... (simulate)
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import fields
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


class ConfigError(ValueError):
    """A configuration problem to report in one line (no traceback)."""


def load_toml(path: str | None) -> dict[str, Any]:
    """Read a TOML config file, or {} when no path is given."""
    if not path:
        return {}
    p = Path(path)
    try:
        with p.open("rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except PermissionError:
        raise ConfigError(f"config file not readable: {path}") from None
    except OSError as exc:  # a directory, an I/O error, ...
        raise ConfigError(f"config file not readable: {path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"config file {path} is not valid TOML: not UTF-8") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path} is not valid TOML: {exc}") from None
    known = {"controller", "simulation", "vehicle", "onboard", "flight", "measurement"}
    unknown = set(data) - known
    if unknown:
        raise ConfigError(f"config file {path}: unknown tables {sorted(unknown)} (known: {sorted(known)})")
    return data


def positive_float(text: str) -> float:
    """argparse type: a finite float > 0."""
    value = finite_float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def nonnegative_float(text: str) -> float:
    """argparse type: a finite float >= 0."""
    value = finite_float(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
    return value


def finite_float(text: str) -> float:
    """argparse type: a finite float."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite, got {text}")
    return value


def pick(cli_value: Any, table: dict[str, Any], key: str, default: Any) -> Any:
    """CLI value if given, else the config-file value, else the default."""
    if cli_value is not None:
        return cli_value
    return table.get(key, default)


def dataclass_overrides(cls: Any, table: dict[str, Any], cli: dict[str, Any]) -> dict[str, Any]:
    """Merge a config table and CLI values for the fields of a dataclass."""
    names = {f.name for f in fields(cls)}
    unknown = set(table) - names
    if unknown:
        raise ConfigError(f"unknown {cls.__name__} settings {sorted(unknown)} (known: {sorted(names)})")
    out = dict(table)
    out.update({k: v for k, v in cli.items() if v is not None and k in names})
    return out
