"""The simulated specimen as a source: ``synthetic:`` URIs, `SyntheticSource`.

The device at the boundary that tests, demos and benchmarks share: frames of a
`rtcorr.core.synthetic.Specimen` under prescribed motion, with the exact ground truth
(`SyntheticSource.truth`, `SyntheticSource.specimen`). Frame ``i`` is the image at
``t = i / fps``; every motion is at rest in frame 0 (a constant ``u`` or ``exx`` holds
from frame 1 on), so the truth is what a measurement against frame 0 reports. The frames
come as fast as they are rendered (about 20-30 ms for 640 x 480), so wrap the source in
`rtcorr.io.sources.realtime` to pace it like a camera.

URI grammar
-----------
::

    synthetic:[?PARAM=VALUE[&PARAM=VALUE...]]

*Specimen and stream parameters*

``size=WIDTHxHEIGHT``
    Columns x rows, default ``640x480``.
``fps``
    Frame rate in Hz, default 100.
``frames``
    Number of frames. With it the source is a sequence (`SyntheticSequence`: ``len``,
    random access, slicing); without it an endless stream.
``noise``
    Standard deviation of the Gaussian noise in grey levels, default 1.
``seed``
    Seed of the pattern and noise, default 0.
``bit_depth``
    8, 10, 12, 14 or 16, default 8 (uint8; uint16 above 8 bits).
``speckle_size``, ``density``, ``contrast``, ``background``, ``margin``, ``size_spread``,
``truncate``, ``sampling`` (``point`` or ``area``)
    As for `~rtcorr.core.synthetic.Specimen`.

*Motions*

``motion=NAME[+NAME...]``
    The superposed motions: ``translation`` (`~rtcorr.core.synthetic.Translation`),
    ``harmonic`` (`~rtcorr.core.synthetic.Harmonic`), ``strain``
    (`~rtcorr.core.synthetic.UniformStrain`), ``vibration``
    (`~rtcorr.core.synthetic.Vibration`), ``jitter`` (`~rtcorr.core.synthetic.CameraJitter`),
    or ``none`` for a still specimen. A name may repeat: its occurrences are labelled
    ``vibration``, ``vibration2``, ``vibration3``...

Each motion takes the fields of its class, with the class's defaults:
``translation``: ``u``, ``v``, ``velocity_u``, ``velocity_v``; ``harmonic``:
``amplitude_u``, ``amplitude_v``, ``frequency``, ``phase``; ``strain``: ``exx``, ``eyy``,
``exx_rate``, ``eyy_rate``, ``centre=CX,CY``; ``vibration``: ``amplitude``,
``frequency``, ``mode``, ``axis`` (``u`` or ``v``), ``length``, ``phase``; ``jitter``:
``amplitude``, ``seed``, ``components``, ``frequency_range=LOW,HIGH``.

A field may be written plainly (``frequency=2``) when exactly one of the motions has it,
or prefixed with the motion's label and a dot (``harmonic.frequency=2``,
``vibration2.mode=2``), which is required when several have it. A plain name that is a
specimen parameter is the specimen's: ``seed`` seeds the pattern, ``jitter.seed`` the
jitter. Unknown or ambiguous names, repeated parameters and bad values are refused with
a message that says which and lists what is accepted.

Without ``motion`` the source is the demo's specimen: ``harmonic`` with
``amplitude_v=3`` px and ``frequency=2`` Hz (plain or ``harmonic.``-prefixed fields
override these), noise 1, 640 x 480, 100 fps, 8 bits. Parameters can also be passed as
keyword arguments (``SyntheticSource("synthetic:", frames=10)``), which override the URI's.

Examples
--------
The demo::

    synthetic:

5 px/s to the right for 1 s::

    synthetic:?motion=translation&velocity_u=5&frames=100

The demo shaken by the camera::

    synthetic:?motion=harmonic+jitter&amplitude_v=3&frequency=2&jitter.amplitude=0.2

Two modes of a beam::

    synthetic:?motion=vibration+vibration&vibration.frequency=8
    &vibration2.mode=2&vibration2.frequency=31

(one line, without the break).
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any
from urllib.parse import parse_qsl, urlencode

import numpy as np
import numpy.typing as npt

from rtcorr.core.errors import InvalidInputError
from rtcorr.core.synthetic import (
    CameraJitter,
    Harmonic,
    Motion,
    Specimen,
    Translation,
    UniformStrain,
    Vibration,
)
from rtcorr.io.sources._base import Frame, FrameSequence, FrameSource, fspath

__all__ = ["DEMO_URI", "MOTIONS", "SyntheticSequence", "SyntheticSource", "parse_synthetic"]

#: The demo's specimen, spelled out.
DEMO_URI = (
    "synthetic:?motion=harmonic&amplitude_v=3&frequency=2&noise=1&size=640x480&fps=100"
    "&seed=0&bit_depth=8"
)

#: Motion names of the URI and their classes.
MOTIONS: dict[str, type[Any]] = {
    "translation": Translation,
    "harmonic": Harmonic,
    "strain": UniformStrain,
    "vibration": Vibration,
    "jitter": CameraJitter,
}
_ALIASES = {
    "uniform_strain": "strain",
    "uniformstrain": "strain",
    "camera_jitter": "jitter",
    "camerajitter": "jitter",
}
_NO_MOTION = ("none", "static", "still")
_DEMO_MOTION = {"amplitude_v": 3.0, "frequency": 2.0}

_SPECIMEN_FLOATS = (
    "noise",
    "speckle_size",
    "density",
    "contrast",
    "background",
    "margin",
    "size_spread",
    "truncate",
)
_GLOBALS = ("size", "fps", "frames", "seed", "bit_depth", "sampling", *_SPECIMEN_FLOATS)
_DEFAULTS: dict[str, Any] = {
    "size": (640, 480),
    "fps": 100.0,
    "noise": 1.0,
    "seed": 0,
    "bit_depth": 8,
}

GRAMMAR = (
    "synthetic:[?PARAM=VALUE&...]; specimen parameters: "
    + ", ".join(_GLOBALS)
    + " (size=WIDTHxHEIGHT); motion=NAME[+NAME...] with NAME in "
    + ", ".join([*MOTIONS, "none"])
    + "; each motion's fields plainly (frequency=2) when only one motion has them, else "
    "prefixed by its label (harmonic.frequency=2; a repeated motion's labels are "
    "vibration, vibration2, ...). Fields: "
    + "; ".join(
        f"{name}: {', '.join(f.name for f in dataclasses.fields(cls) if f.init)}"
        for name, cls in MOTIONS.items()
    )
)


@dataclass(frozen=True)
class SyntheticSpec:
    """A parsed ``synthetic:`` URI: what the specimen and the source are made of.

    Parameters
    ----------
    specimen : dict
        Keyword arguments of `~rtcorr.core.synthetic.Specimen` (``shape``, ``fps``, ...).
    motions : tuple of (str, Motion)
        Each motion's label and model.
    frames : int or None
        The number of frames, or None for an endless stream.
    uri : str
        The canonical URI, every effective parameter spelled out.
    """

    specimen: dict[str, Any]
    motions: tuple[tuple[str, Motion], ...]
    frames: int | None
    uri: str


def _fail(message: str) -> InvalidInputError:
    return InvalidInputError(f"synthetic: {message}. Grammar: {GRAMMAR}")


def _to_float(key: str, value: Any) -> float:
    try:
        # A query string decodes "+" as a space: 1e+3 arrives as "1e 3".
        number = float(value.replace(" ", "+") if isinstance(value, str) else value)
    except (TypeError, ValueError):
        raise _fail(f"{key} must be a number, got {value!r}") from None
    if not math.isfinite(number):
        raise _fail(f"{key} must be finite, got {value!r}")
    return number


def _to_int(key: str, value: Any) -> int:
    if isinstance(value, bool):
        raise _fail(f"{key} must be an integer, got {value!r}")
    if isinstance(value, int | np.integer):
        return int(value)
    text = str(value).strip()
    try:
        return int(text)
    except ValueError:
        pass
    number = _to_float(key, value)
    if number != int(number):
        raise _fail(f"{key} must be an integer, got {value!r}")
    return int(number)


def _to_pair(key: str, value: Any) -> tuple[float, float]:
    items = value if isinstance(value, list | tuple) else str(value).split(",")
    if len(items) != 2:
        raise _fail(f"{key} must be two numbers A,B, got {value!r}")
    return (_to_float(key, items[0]), _to_float(key, items[1]))


def _to_size(value: Any) -> tuple[int, int]:
    if isinstance(value, list | tuple) and len(value) == 2:
        cols, rows = value
    else:
        parts = str(value).lower().replace("×", "x").split("x")
        if len(parts) != 2:
            raise _fail(f"size must be WIDTHxHEIGHT (columns x rows) like 640x480, got {value!r}")
        cols, rows = parts
    c, r = _to_int("size width", cols), _to_int("size height", rows)
    if c < 1 or r < 1:
        raise _fail(f"size must be two positive integers WIDTHxHEIGHT, got {value!r}")
    return c, r


_FIELD_KINDS = {
    "mode": "int",
    "components": "int",
    "seed": "int",
    "axis": "str",
    "centre": "pair",
    "frequency_range": "pair",
}


def _field_value(key: str, name: str, value: Any) -> Any:
    kind = _FIELD_KINDS.get(name, "float")
    if kind == "int":
        return _to_int(key, value)
    if kind == "pair":
        return _to_pair(key, value)
    if kind == "str":
        return str(value).strip()
    return _to_float(key, value)


def _motion_fields(cls: type[Any]) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls) if f.init)


def _canonical(value: Any) -> str:
    if isinstance(value, tuple):
        return ",".join(_canonical(v) for v in value)
    if isinstance(value, float):
        return f"{value:g}" if value == value else "nan"
    return str(value)


def parse_synthetic(source: str, overrides: Mapping[str, Any] | None = None) -> SyntheticSpec:
    """Parse a ``synthetic:`` URI (see the module docstring for the grammar).

    Parameters
    ----------
    source : str
        The URI, e.g. ``"synthetic:?motion=harmonic&amplitude_v=3&frames=10"``.
    overrides : mapping, optional
        Parameters that replace or add to the URI's, with the same names.

    Returns
    -------
    SyntheticSpec
        The specimen's arguments, the motions, the frame count and the canonical URI.

    Raises
    ------
    InvalidInputError
        If `source` is not a ``synthetic:`` URI, or a parameter is unknown, ambiguous,
        repeated or has a bad value; the message gives the grammar.

    Examples
    --------
    >>> spec = parse_synthetic("synthetic:?motion=translation&u=0.5&frames=3&size=64x48")
    >>> spec.specimen["shape"], spec.frames, spec.motions[0][1]
    ((48, 64), 3, Translation(u=0.5, v=0.0, velocity_u=0.0, velocity_v=0.0))
    """
    if not source.lower().startswith("synthetic:"):
        raise InvalidInputError(f"not a synthetic: URI: {source!r}")
    rest = source[len("synthetic:") :]
    if rest.startswith("//"):
        rest = rest[2:]
    if rest and not rest.startswith("?"):
        raise _fail(f"parameters follow a '?', as in synthetic:?frames=10; got {source!r}")
    query = rest[1:]
    try:
        pairs = parse_qsl(query, keep_blank_values=True, strict_parsing=bool(query))
    except ValueError as exc:
        raise _fail(f"cannot parse the query {query!r} ({exc})") from None
    params: dict[str, Any] = {}
    for key, value in pairs:
        key = key.strip().lower()
        if key in params:
            raise _fail(f"parameter {key!r} is given twice")
        params[key] = value
    for key, value in (overrides or {}).items():
        params[str(key).lower()] = value

    # The motions and their labels.
    motion_text = params.pop("motion", None)
    demo = motion_text is None
    names: list[str] = []
    if demo:
        names = ["harmonic"]
    else:
        for raw in str(motion_text).replace(" ", "+").split("+"):
            name = raw.strip().lower()
            if not name:
                continue
            name = _ALIASES.get(name, name)
            if name in _NO_MOTION:
                continue
            if name not in MOTIONS:
                raise _fail(f"unknown motion {raw!r} in motion={motion_text!r}")
            names.append(name)
    labels: list[str] = []
    for name in names:
        count = sum(1 for n in names[: len(labels) + 1] if n == name)
        labels.append(name if count == 1 else f"{name}{count}")
    fields = {
        label: _motion_fields(MOTIONS[name]) for label, name in zip(labels, names, strict=True)
    }
    values: dict[str, dict[str, Any]] = {label: {} for label in labels}
    if demo:
        values["harmonic"].update(_DEMO_MOTION)

    # Assign every parameter: the specimen's, a prefixed motion field, or a plain one.
    specimen_args: dict[str, Any] = dict(_DEFAULTS)
    for key, value in params.items():
        if key in _GLOBALS:
            specimen_args[key] = value
            continue
        if "." in key:
            label, name = key.split(".", 1)
            if label not in fields:
                raise _fail(
                    f"{key!r} names the motion {label!r}, which is not among the motions "
                    f"{labels or 'none'}"
                )
            if name not in fields[label]:
                raise _fail(f"{label} has no field {name!r} (it has {', '.join(fields[label])})")
            values[label][name] = _field_value(key, name, value)
            continue
        owners = [label for label in labels if key in fields[label]]
        if not owners:
            raise _fail(f"unknown parameter {key!r}")
        if len(owners) > 1:
            raise _fail(
                f"parameter {key!r} is ambiguous: {' and '.join(owners)} both have it; write "
                + " or ".join(f"{o}.{key}=..." for o in owners)
            )
        values[owners[0]][key] = _field_value(key, key, value)

    motions: list[tuple[str, Motion]] = []
    for label, name in zip(labels, names, strict=True):
        try:
            motions.append((label, MOTIONS[name](**values[label])))
        except (InvalidInputError, TypeError, ValueError) as exc:
            raise _fail(f"motion {label}: {exc}") from None

    cols, rows = _to_size(specimen_args.pop("size"))
    frames_value = specimen_args.pop("frames", None)
    frames = None
    if frames_value not in (None, ""):
        frames = _to_int("frames", frames_value)
        if frames < 1:
            raise _fail(
                f"frames must be >= 1 (or left out for an endless stream), got {frames_value!r}"
            )
    kwargs: dict[str, Any] = {"shape": (rows, cols)}
    for key, value in specimen_args.items():
        if key in ("seed", "bit_depth"):
            kwargs[key] = _to_int(key, value)
        elif key == "sampling":
            kwargs[key] = str(value).strip().lower()
        else:
            kwargs[key] = _to_float(key, value)

    canonical: list[tuple[str, str]] = []
    if labels:
        canonical.append(("motion", "+".join(names)))
    else:
        canonical.append(("motion", "none"))
    for label, _ in motions:
        for name, value in values[label].items():
            canonical.append((f"{label}.{name}", _canonical(value)))
    canonical.append(("size", f"{cols}x{rows}"))
    for key in sorted(kwargs):
        if key != "shape":
            canonical.append((key, _canonical(kwargs[key])))
    if frames is not None:
        canonical.append(("frames", str(frames)))
    uri = "synthetic:?" + urlencode(canonical, safe=",+")
    return SyntheticSpec(specimen=kwargs, motions=tuple(motions), frames=frames, uri=uri)


class SyntheticSource(FrameSource):
    """The simulated specimen as a source, from a ``synthetic:`` URI.

    Without ``frames`` it is an endless stream; with it, an instance of the subclass
    `SyntheticSequence` (a `FrameSequence`). Iterating a stream starts again at frame 0.

    Parameters
    ----------
    source : str
        A ``synthetic:`` URI (see the module docstring), ``"synthetic:"`` for the demo.
    **params
        Parameters of the URI, which they override (``frames=10``, ``noise=0``...).

    Raises
    ------
    InvalidInputError
        If a parameter is unknown, ambiguous or has a bad value.

    Examples
    --------
    >>> src = SyntheticSource("synthetic:?motion=translation&velocity_u=10&size=64x48&frames=5")
    >>> len(src), src.shape, src.frame_rate, src[2].time, src.truth(2)
    (5, (48, 64), 100.0, 0.02, (0.2, 0.0))
    """

    format_name = "synthetic"
    format_title = "synthetic specimen"
    schemes = ("synthetic",)

    def __new__(
        cls, source: str | os.PathLike[str] = "synthetic:", **params: Any
    ) -> SyntheticSource:
        """Make a `SyntheticSequence` when the parameters give ``frames``, else a stream."""
        if cls is SyntheticSource:
            spec = parse_synthetic(fspath(source), params)
            if spec.frames is not None:
                cls = SyntheticSequence
        return super().__new__(cls)

    def __init__(self, source: str | os.PathLike[str] = "synthetic:", **params: Any) -> None:
        spec = parse_synthetic(fspath(source), params)
        if isinstance(self, FrameSequence) and spec.frames is None:
            raise InvalidInputError(
                f"a SyntheticSequence needs frames=N, got {fspath(source)!r}; without it "
                "SyntheticSource gives an endless stream"
            )
        try:
            specimen = Specimen(motions=[m for _, m in spec.motions], **spec.specimen)
        except InvalidInputError as exc:
            raise InvalidInputError(f"synthetic: {exc} (in {spec.uri})") from None
        self._spec = spec
        self._specimen = specimen
        self._source = fspath(source)
        self._shape = specimen.shape
        self._dtype = specimen.dtype
        self._frame_rate = specimen.fps
        self._bit_depth = specimen.bit_depth
        self._extra = {
            "uri": spec.uri,
            "motions": [{"label": label, "model": repr(model)} for label, model in spec.motions],
            "noise": specimen.noise,
            "seed": spec.specimen.get("seed", 0),
        }

    @classmethod
    def probe(cls, source: str) -> str | None:
        """Accept a well-formed ``synthetic:`` URI; explain the grammar otherwise."""
        if not source.lower().startswith("synthetic:"):
            return "not a synthetic: URI"
        try:
            parse_synthetic(source)
        except InvalidInputError as exc:
            return str(exc)
        return None

    @property
    def specimen(self) -> Specimen:
        """The `~rtcorr.core.synthetic.Specimen` that renders the frames."""
        return self._specimen

    @property
    def uri(self) -> str:
        """The canonical URI: every effective parameter spelled out."""
        return self._spec.uri

    @property
    def description(self) -> str:
        """One line for ``meta.json``, with the canonical URI (every parameter spelled out)."""
        rows, cols = self._shape
        return (
            f"synthetic specimen {self._spec.uri}: {self._count_text()} of {cols}x{rows} px, "
            f"{self._bit_depth}-bit, {self._frame_rate:g} fps"
        )

    def truth(
        self, index: int, x: npt.ArrayLike | None = None, y: npt.ArrayLike | None = None
    ) -> tuple[Any, Any]:
        """Return the true displacement ``(u, v)`` in px of material points at frame `index`.

        Parameters
        ----------
        index : int
            Frame index (time ``index / fps``).
        x, y : array_like, optional
            Reference coordinates (column, row) of the points; default the frame centre.

        Returns
        -------
        u, v : float or ndarray
            Floats for scalar `x`, `y`; arrays of their broadcast shape otherwise. Zero
            in frame 0, the reference state.
        """
        rows, cols = self._shape
        xs = (cols - 1) / 2.0 if x is None else x
        ys = (rows - 1) / 2.0 if y is None else y
        u, v = self._specimen.displacement(xs, ys, index / self._specimen.fps)
        if np.ndim(u) == 0:
            return float(u), float(v)
        return u, v

    def _render(self, index: int) -> Frame:
        image = self._specimen.frame(index)
        return Frame(index, index / self._specimen.fps, image, {})

    def __iter__(self) -> Iterator[Frame]:
        """Yield frames 0, 1, 2, ... endlessly (a stream) or all of them (a sequence)."""
        index = 0
        while True:
            self._check_open()
            yield self._render(index)
            index += 1


class SyntheticSequence(SyntheticSource, FrameSequence):
    """A ``synthetic:`` source with ``frames=N``: a sequence of N frames.

    Made by `SyntheticSource` when the URI gives ``frames``; see there.
    """

    def __len__(self) -> int:
        """Return the number of frames (the URI's ``frames``)."""
        assert self._spec.frames is not None
        return self._spec.frames

    def _read(self, index: int) -> Frame:
        return self._render(index)

    __iter__ = FrameSequence.__iter__
