"""A site's ``[[alerts]]``: what each rule watches, its thresholds, where it sends.

Three kinds of rule, by their keys::

    [[alerts]]                      # a quantity of the series
    name = "crack opening"
    quantity = "crack_strain"       # a column: crack_strain, p1_v, battery_v, ...
    above = 0.002                   # and/or below = ...
    rate_per_day = 0.0005           # optional: |change over the last `window_days`| / day
    window_days = 1.0               # optional, default 1
    webhook = "http://alerts.example/hook"

    [[alerts]]                      # silence
    name = "no images"
    missing_for_hours = 6

    [[alerts]]                      # health
    name = "battery low"
    battery_below = 11.5

A rule may name ``webhook`` (an ``http://`` or ``https://`` URL) and ``apprise`` (an
Apprise URL: ``mailto://``, ``ntfy://``, ...); with neither, the alert is shown on the
dashboard only.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlsplit

from rtcorr.io.config import ConfigError

__all__ = ["HEALTH_COLUMNS", "AlertRule", "parse_alerts"]

#: The health columns a log may give (the series' last columns), in their order.
HEALTH_COLUMNS = (
    "battery_v",
    "cpu_temperature_c",
    "free_disk_mb",
    "signal_dbm",
    "clock_synced",
)
_KEYS = (
    "name",
    "quantity",
    "above",
    "below",
    "rate_per_day",
    "window_days",
    "missing_for_hours",
    "battery_below",
    "webhook",
    "apprise",
)


@dataclass(frozen=True)
class AlertRule:
    """One ``[[alerts]]`` table.

    Attributes
    ----------
    name : str
        Unique within the site.
    kind : {"quantity", "missing", "battery"}
        What the rule watches.
    quantity : str or None
        The series column (``kind == "quantity"``).
    above, below : float or None
        Raised while the value is above `above` or below `below`.
    rate_per_day : float or None
        Raised while the value changed by more than this per day over `window_days`.
    window_days : float
        The window of `rate_per_day`.
    missing_for_hours : float or None
        Raised while the site has sent no image for this long.
    battery_below : float or None
        Raised while the latest log's ``battery_v`` is below this.
    webhook : str or None
        Where the JSON message is POSTed.
    apprise : str or None
        An Apprise URL the message also goes to.
    """

    name: str
    kind: str
    quantity: str | None = None
    above: float | None = None
    below: float | None = None
    rate_per_day: float | None = None
    window_days: float = 1.0
    missing_for_hours: float | None = None
    battery_below: float | None = None
    webhook: str | None = None
    apprise: str | None = None


def _number(table: Mapping[str, Any], key: str, where: str, positive: bool = False) -> float | None:
    value = table.get(key)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(f"{where}{key} must be a number, got {value!r}")
    if positive and not value > 0:
        raise ConfigError(f"{where}{key} must be > 0, got {value!r}")
    return float(value)


def parse_alerts(tables: Iterable[Any], *, columns: Iterable[str]) -> tuple[AlertRule, ...]:
    """Read and check a site's ``[[alerts]]``.

    Parameters
    ----------
    tables : iterable of mapping
        The parsed tables.
    columns : iterable of str
        The site's measurement columns (``p1_u`` ...); with `HEALTH_COLUMNS`, what a
        ``quantity`` may name.

    Raises
    ------
    ConfigError
        For an unknown key or quantity, a rule of no kind or of two, a bad number, a
        duplicate name or a URL that is not http(s).
    """
    known = (*columns, *HEALTH_COLUMNS)
    rules: list[AlertRule] = []
    for k, table in enumerate(tables):
        if not isinstance(table, Mapping):
            raise ConfigError(f"alerts[{k}] must be a table")
        label = table.get("name")
        where = f"alerts[{k}]" + (f" ({label!r})" if isinstance(label, str) else "") + ": "
        unknown = sorted(set(table) - set(_KEYS))
        if unknown:
            raise ConfigError(f"{where}unknown key {unknown[0]!r}; valid: {', '.join(_KEYS)}")
        if not isinstance(label, str) or not 1 <= len(label) <= 64:
            raise ConfigError(f"{where}name must be a string of 1 to 64 characters")
        if any(rule.name == label for rule in rules):
            raise ConfigError(f"{where}another alert is already called {label!r}")
        kinds = [
            kind
            for kind, key in (
                ("quantity", "quantity"),
                ("missing", "missing_for_hours"),
                ("battery", "battery_below"),
            )
            if key in table
        ]
        if len(kinds) != 1:
            raise ConfigError(
                f"{where}give exactly one of quantity, missing_for_hours, battery_below"
            )
        quantity = table.get("quantity")
        above = _number(table, "above", where)
        below = _number(table, "below", where)
        rate = _number(table, "rate_per_day", where, positive=True)
        if kinds[0] == "quantity":
            if not isinstance(quantity, str) or quantity not in known:
                raise ConfigError(
                    f"{where}quantity {quantity!r} is no column of the site's series; "
                    f"valid: {', '.join(known[:12])}{' ...' if len(known) > 12 else ''}"
                )
            if above is None and below is None and rate is None:
                raise ConfigError(f"{where}give above, below or rate_per_day")
        elif above is not None or below is not None or rate is not None:
            raise ConfigError(f"{where}above, below and rate_per_day go with a quantity")
        urls: dict[str, str | None] = {}
        for key in ("webhook", "apprise"):
            url = table.get(key)
            if url is not None and not isinstance(url, str):
                raise ConfigError(f"{where}{key} must be a URL string")
            urls[key] = url
        webhook = urls["webhook"]
        if webhook is not None and (
            urlsplit(webhook).scheme not in ("http", "https") or not urlsplit(webhook).hostname
        ):
            raise ConfigError(f"{where}webhook must be an http:// or https:// URL")
        rules.append(
            AlertRule(
                name=label,
                kind=kinds[0],
                quantity=quantity if kinds[0] == "quantity" else None,
                above=above,
                below=below,
                rate_per_day=rate,
                window_days=_number(table, "window_days", where, positive=True) or 1.0,
                missing_for_hours=_number(table, "missing_for_hours", where, positive=True),
                battery_below=_number(table, "battery_below", where),
                webhook=webhook,
                apprise=urls["apprise"],
            )
        )
    return tuple(rules)
