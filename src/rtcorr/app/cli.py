"""The ``rtcorr`` command line: one function per verb, nothing else."""

from __future__ import annotations

import sys

import numpy as np

try:
    import typer
except ImportError:  # pragma: no cover - exercised only without the extra
    typer = None  # type: ignore[assignment]

__all__ = ["app", "main"]


def _missing_extra() -> None:
    sys.stderr.write(
        "rtcorr's command line needs Typer: install the 'cli' extra, "
        "for example `pip install 'rtcorr[cli]'`\n"
    )
    raise SystemExit(1)


if typer is not None:
    app = typer.Typer(
        help="rtcorr: real-time optical measurement of displacements and strains.",
        no_args_is_help=True,
        add_completion=False,
    )

    @app.command()
    def demo(
        frames: int = typer.Option(100, min=1, help="Frames to measure (100 frames/s)."),
        amplitude: float = typer.Option(3.0, help="Amplitude of the harmonic motion, px."),
        frequency: float = typer.Option(2.0, help="Frequency of the motion, Hz."),
        noise: float = typer.Option(1.0, min=0.0, help="Camera noise σ, grey levels."),
        subset: int = typer.Option(64, min=8, help="Subset size N, px."),
        upsample: int = typer.Option(100, min=1, help="Upsampling κ: results in 1/κ px."),
        every: int = typer.Option(10, min=1, help="Print every n-th frame."),
    ) -> None:
        """Measure the simulated specimen in harmonic motion and compare with the truth."""
        from rtcorr.app.demo import run_demo

        typer.echo(
            f"Simulated specimen 640 × 480 px, 8-bit, noise σ = {noise:g}; harmonic motion "
            f"v = {amplitude:g} sin(2π·{frequency:g}·t) px; N = {subset}, κ = {upsample}"
        )
        typer.echo(
            f"{'frame':>5} {'time_s':>7} {'true_v':>9} {'p1_v':>9} {'p2_v':>9} "
            f"{'error':>8} {'e1_ext':>9}"
        )

        def show(index: int, t: float, truth: float, v: np.ndarray, extension: float) -> None:
            truth = round(truth, 6) + 0.0  # no "-0.0000" where sin(2π) is -2e-16
            if index % every == 0:
                error = float(np.max(np.abs(v - truth)))
                typer.echo(
                    f"{index:5d} {t:7.3f} {truth:9.4f} {v[0]:9.4f} {v[1]:9.4f} "
                    f"{error:8.4f} {extension:9.4f}"
                )

        result = run_demo(
            frames=frames,
            amplitude=amplitude,
            frequency=frequency,
            noise=noise,
            subset=subset,
            upsample=upsample,
            on_sample=show,
        )
        typer.echo(
            f"RMS error of v: {result.rms_error:.4f} px over {frames} frames; extension "
            f"RMS {float(np.sqrt(np.mean(result.extension**2))):.4f} px (truth 0); "
            f"{result.frames_per_second:.0f} frames/s measured"
        )

    @app.command()
    def version() -> None:
        """Print the version of rtcorr."""
        from rtcorr import __version__

        typer.echo(__version__)

else:  # pragma: no cover
    app = None


def main() -> None:
    """Run the command line."""
    if app is None:
        _missing_extra()
    else:
        app()
