"""Draw the figures of the documentation from the code as it is.

Run: ``.venv/bin/python docs/figures/make_figures.py`` (needs the ``docs`` extra).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from skimage.registration import phase_cross_correlation

from rtcorr import Point, Tracker, register_many
from rtcorr.app.demo import run_demo
from rtcorr.core.synthetic import Specimen, Translation

HERE = Path(__file__).resolve().parent
N = 64
SHAPE = (360, 480)
#: rtcorr without its 1/κ rounding, to show what is left of the bias.
FINE = 10**6
CENTRES = [(120, 100), (240, 180), (360, 260), (200, 260), (300, 100)]


def bias_figure() -> None:
    """Plot the error of u against the true shift, four ways, on the same subsets."""
    shifts = np.linspace(-2, 2, 41) + 0.0123
    reference = Specimen(SHAPE, seed=7, quantize=False).reference()
    points = [Point(f"p{k}", float(x), float(y)) for k, (x, y) in enumerate(CENTRES)]
    window = np.outer(np.hanning(N), np.hanning(N))
    curves: dict[str, list[float]] = {
        "scikit-image, plain": [],
        "scikit-image, zero-mean Hann": [],
        "rtcorr.register_many": [],
        "rtcorr.Tracker": [],
    }
    for u in shifts:
        frame = Specimen(SHAPE, seed=7, quantize=False, motions=[Translation(u=u)]).frame(1)
        refs = np.stack([reference[y - 32 : y + 32, x - 32 : x + 32] for x, y in CENTRES])
        curs = np.stack([frame[y - 32 : y + 32, x - 32 : x + 32] for x, y in CENTRES])
        plain, hann = [], []
        for a, b in zip(refs, curs, strict=True):
            plain.append(
                -phase_cross_correlation(a, b, upsample_factor=1000, normalization=None)[0][1]
            )
            a0, b0 = (a - a.mean()) * window, (b - b.mean()) * window
            hann.append(
                -phase_cross_correlation(a0, b0, upsample_factor=1000, normalization=None)[0][1]
            )
        curves["scikit-image, plain"].append(float(np.mean(plain)) - u)
        curves["scikit-image, zero-mean Hann"].append(float(np.mean(hann)) - u)
        curves["rtcorr.register_many"].append(
            float(register_many(refs, curs, upsample=FINE).u.mean()) - u
        )
        sample = Tracker(reference, points, upsample=FINE).update(frame)
        curves["rtcorr.Tracker"].append(float(sample.u.mean()) - u)
    figure, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for name, errors in curves.items():
        axes[0].plot(shifts, errors, label=name)
    axes[0].set(
        xlabel="true shift u (px)",
        ylabel="mean error of u (px)",
        title="N = 64, noise-free speckle",
    )
    axes[0].legend(fontsize=8)
    axes[0].grid(alpha=0.3)
    for name in ("rtcorr.register_many", "rtcorr.Tracker"):
        axes[1].plot(shifts, np.array(curves[name]) * 1000, label=name)
    axes[1].set(
        xlabel="true shift u (px)",
        ylabel="mean error of u (0.001 px)",
        title="rtcorr without the 1/κ rounding, enlarged",
    )
    axes[1].legend(fontsize=8)
    axes[1].grid(alpha=0.3)
    figure.tight_layout()
    figure.savefig(HERE / "bias.png", dpi=110)


def demo_figure() -> None:
    """Plot the demo's harmonic motion, measured against the truth."""
    result = run_demo(frames=100)
    figure, axes = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    axes[0].plot(result.time, result.truth_v, "k-", lw=3, alpha=0.3, label="truth")
    axes[0].plot(result.time, result.measured_v[:, 0], ".", ms=4, label="p1")
    axes[0].plot(result.time, result.measured_v[:, 1], ".", ms=4, label="p2")
    axes[0].set(ylabel="v (px)", title="rtcorr demo: harmonic motion, 8-bit, noise σ = 1")
    axes[0].legend(fontsize=8)
    error = (result.measured_v - result.truth_v[:, None]) * 1000
    axes[1].plot(result.time, error, ".", ms=4)
    axes[1].set(xlabel="time (s)", ylabel="error (0.001 px)")
    for axis in axes:
        axis.grid(alpha=0.3)
    figure.tight_layout()
    figure.savefig(HERE / "demo.png", dpi=110)


def measure_figure() -> None:
    """Run ``rtcorr synth`` then ``rtcorr measure`` and keep the plot they draw."""
    import shutil
    import tempfile

    from typer.testing import CliRunner

    from rtcorr.app.cli import app

    runner = CliRunner()
    with tempfile.TemporaryDirectory() as folder:
        synth = runner.invoke(
            app,
            [
                "synth",
                "--out",
                f"{folder}/seq",
                "--format",
                "ffv1",
                "--frames",
                "200",
                "--motion",
                "harmonic+strain&amplitude_v=2&frequency=1&exx_rate=0.01",
            ],
        )
        assert synth.exit_code == 0, synth.output
        measure = runner.invoke(
            app,
            [
                "measure",
                f"{folder}/seq/sequence.mkv",
                "--out",
                f"{folder}/results",
                "-p",
                "left=160,240",
                "-p",
                "right=480,240",
                "-e",
                "gauge=left,right",
            ],
        )
        assert measure.exit_code == 0, measure.output
        shutil.copy(f"{folder}/results/plot.png", HERE / "measure.png")


def monitoring_figure() -> None:
    """Draw the monitoring server's architecture: stations, uploads, queue, workers, views."""
    from matplotlib.patches import FancyArrowPatch, FancyBboxPatch

    figure, axes = plt.subplots(figsize=(10, 4.6))
    axes.set_xlim(0, 10)
    axes.set_ylim(0, 4.6)
    axes.axis("off")
    boxes = {
        "stations": (0.1, 2.6, "stations\n(any tus client,\nrtcorr station)", "#dbe9f6"),
        "uploads": (
            2.4,
            2.6,
            "tus 1.0 uploads\n/api/v1/uploads\ntoken · checksum\nsize · image checks",
            "#fde9d9",
        ),
        "store": (2.4, 0.4, "images/\ncontent-addressed\nby SHA-256", "#eeeeee"),
        "db": (
            4.9,
            1.5,
            "database\nSQLite or PostgreSQL\nsites · images · logs\njobs · results · alerts",
            "#e2f0d9",
        ),
        "workers": (
            7.4,
            2.6,
            "analysis workers\ntracker vs the site's\nreference (small mode)",
            "#fff2cc",
        ),
        "alerts": (7.4, 0.4, "alert service\nhysteresis · webhooks\napprise · retries", "#f8d7da"),
        "views": (4.9, 3.55, "dashboard · REST API · export\n(viewer token)", "#e4dfec"),
    }
    for x, y, text, colour in boxes.values():
        axes.add_patch(
            FancyBboxPatch((x, y), 2.1, 0.95, boxstyle="round,pad=0.05", fc=colour, ec="#555")
        )
        axes.text(x + 1.05, y + 0.475, text, ha="center", va="center", fontsize=8.5)

    def arrow(a: tuple[float, float], b: tuple[float, float], label: str = "") -> None:
        axes.add_patch(FancyArrowPatch(a, b, arrowstyle="-|>", mutation_scale=12, color="#333"))
        if label:
            axes.text(
                (a[0] + b[0]) / 2,
                (a[1] + b[1]) / 2 + 0.08,
                label,
                fontsize=7.5,
                ha="center",
                color="#333",
            )

    arrow((2.25, 3.07), (2.4, 3.07), "")
    arrow((3.45, 2.6), (3.45, 1.4), "file")
    arrow((4.55, 2.9), (4.9, 2.2), "image, log, job")
    arrow((7.05, 2.2), (7.4, 2.9), "claim")
    arrow((7.4, 2.75), (7.05, 2.05), "result")
    arrow((8.45, 2.6), (8.45, 1.4), "notify")
    arrow((7.4, 0.85), (7.05, 1.6), "events")
    arrow((5.95, 2.5), (5.95, 3.55), "read")
    axes.text(
        0.15,
        0.2,
        "rtcorr server serve: one process (several on PostgreSQL)",
        fontsize=8,
        color="#555",
    )
    figure.tight_layout()
    figure.savefig(HERE / "monitoring-architecture.png", dpi=110)
    plt.close(figure)


if __name__ == "__main__":
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        bias_figure()
        demo_figure()
        measure_figure()
        monitoring_figure()
    print(f"wrote bias.png, demo.png, measure.png and monitoring-architecture.png in {HERE}")
