"""A site's configuration: SITE.toml, a measurement config with ``[monitoring]`` and alerts.

A site is one camera view. Its SITE.toml is a measurement configuration (DESIGN.md:
points, extensometers, ``reference_point``, subset, upsample, px_per_mm, shape) and two
more tables::

    [monitoring]
    every_hours = 1.0          # one image expected per hour: the site's availability

    [[alerts]]                 # rtcorr.app.monitor.server.alerts
    name = "crack opening"
    quantity = "crack_strain"
    above = 0.002
    webhook = "http://alerts.example/hook"

Each image is measured against the site's reference alone, whatever arrived before it (a
late image takes its place in capture order), so the mode is the small one: a config
asking for ``mode = "large"`` is refused.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rtcorr.app.monitor.server.alert_rules import AlertRule, parse_alerts
from rtcorr.io.config import ConfigError, MeasurementConfig

__all__ = ["MAX_SITE_CONFIG", "SiteConfig", "load_site_config", "parse_site_config"]

#: Bytes of a SITE.toml: far above any site's (a few kB), far below a harm.
MAX_SITE_CONFIG = 256 * 1024
_MONITORING_KEYS = ("every_hours",)


@dataclass(frozen=True)
class SiteConfig:
    """A site's measurement, its expected cadence and its alerts.

    Attributes
    ----------
    measurement : MeasurementConfig
        What each image is measured for (small mode).
    every_hours : float or None
        Hours between the images a station is expected to send (``[monitoring]``);
        None when not said, and then the availability is not computed.
    alerts : tuple of AlertRule
        The ``[[alerts]]``.
    text : str
        The file's text, as stored.
    """

    measurement: MeasurementConfig
    every_hours: float | None
    alerts: tuple[AlertRule, ...]
    text: str


def parse_site_config(text: str) -> SiteConfig:
    """Read and validate a SITE.toml from its text.

    Raises
    ------
    ConfigError
        For anything `rtcorr.io.config.loads` refuses, the large mode, a relative
        calibration path, a bad ``[monitoring]`` or a bad alert (with its name).
    """
    if len(text.encode()) > MAX_SITE_CONFIG:
        raise ConfigError(f"a site config holds at most {MAX_SITE_CONFIG // 1024} KiB")
    try:
        data: dict[str, Any] = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"TOML syntax error: {error}") from None
    monitoring = data.pop("monitoring", {})
    alerts = data.pop("alerts", [])
    if not isinstance(monitoring, Mapping):
        raise ConfigError("[monitoring] must be a table")
    unknown = sorted(set(monitoring) - set(_MONITORING_KEYS))
    if unknown:
        raise ConfigError(
            f"[monitoring]: unknown key {unknown[0]!r}; valid: {', '.join(_MONITORING_KEYS)}"
        )
    every = monitoring.get("every_hours")
    if every is not None and (
        isinstance(every, bool) or not isinstance(every, int | float) or not every > 0
    ):
        raise ConfigError(f"[monitoring] every_hours must be a number > 0, got {every!r}")
    if not isinstance(alerts, list):
        raise ConfigError("alerts must be an array of tables: [[alerts]]")
    measurement = MeasurementConfig.from_dict(data)
    if measurement.mode != "small":
        raise ConfigError(
            'mode = "large" cannot be a site\'s: every image is measured against the '
            "site's reference alone, in capture order or not; leave mode out (small)"
        )
    if not measurement.points:
        raise ConfigError("a site config needs at least one point: [[points]]")
    if measurement.calibration is not None and not Path(measurement.calibration).is_absolute():
        raise ConfigError(
            f"calibration = {measurement.calibration!r}: a site's calibration must be an "
            "absolute path (the config is stored in the database, away from its folder)"
        )
    columns = _columns(measurement)
    return SiteConfig(
        measurement=measurement,
        every_hours=None if every is None else float(every),
        alerts=parse_alerts(alerts, columns=columns),
        text=text,
    )


def load_site_config(path: Path) -> SiteConfig:
    """Read and validate a SITE.toml file (`parse_site_config`), its name in errors."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such site config") from None
    except UnicodeDecodeError as error:
        raise ConfigError(f"{path}: not a UTF-8 text file ({error})") from None
    try:
        return parse_site_config(text)
    except ConfigError as error:
        raise ConfigError(f"{path}: {error}") from None


def _columns(measurement: MeasurementConfig) -> tuple[str, ...]:
    from rtcorr.core.tracking import columns_for

    return tuple(
        columns_for(
            measurement.points,
            measurement.extensometers,
            shape=measurement.shape,
            uncertainty=measurement.uncertainty,
        )[2:]
    )
