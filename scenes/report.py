"""`craternav report DIR`: one self-contained HTML page (plots and frames inlined) from a run's outputs."""

from __future__ import annotations

import base64
import csv
import html
import io
import math
from pathlib import Path

import numpy as np

from .frames import frame_jsons, read_drawn_rims, read_frame_json
from .io import atomic_write_bytes, read_json_object

__all__ = ["write_report", "read_results", "pose_rate_by", "display_rgb", "draw_ellipses", "write_overlay"]

_NUMERIC = {"frame", "altitude_m", "sun_azimuth_deg", "sun_elevation_deg", "n_truth", "n_detected", "recall",
            "precision", "centre_rms_px", "n_identified", "median_crater_px", "n_correct_ids", "position_error_m",
            "position_error_pct_alt", "attitude_error_deg", "t_render_s", "t_detect_s", "t_identify_s", "t_total_s"}


# The columns the report reads: a results.csv without them would give a report of empty plots and tables.
_NEEDED = ("frame", "status", "pose_ok", "altitude_m", "sun_azimuth_deg", "sun_elevation_deg", "n_correct_ids",
           "recall", "precision", "median_crater_px", "position_error_pct_alt", "attitude_error_deg", "t_render_s",
           "t_detect_s", "t_identify_s")


def _cell(path: Path, line: int, key: str, value: str | None):
    """One ``results.csv`` cell as the report uses it: a float (empty to NaN), a boolean or the text."""
    if key == "frame":  # every row names its frame: the failures table lists them by it
        try:
            frame = float(value)
        except (TypeError, ValueError):
            frame = -1.0
        if math.isfinite(frame) and frame >= 0 and frame == int(frame):
            return int(frame)
        expected = "a frame number (an integer >= 0)"
    elif key in _NUMERIC:
        if value in ("", None):
            return float("nan")
        try:
            return float(value)
        except (TypeError, ValueError):
            expected = "a number"
    elif key in ("pose_ok", "wrong_pose"):
        if value in ("True", "False", "", None):
            return value == "True"
        expected = "True or False"
    else:
        return value
    raise ValueError(f"{path}: line {line}, column {key}: expected {expected}, got {value!r}")


def read_results(path: Path) -> list[dict]:
    """``results.csv`` back as dicts of floats (empty cells to NaN) and booleans.

    Raises ValueError, naming the file, for a file that lacks one of the columns the report reads or holds a cell
    that is not of its column's kind.
    """
    try:
        with open(path, newline="") as fh:
            reader = csv.DictReader(fh)
            missing = [c for c in _NEEDED if c not in (reader.fieldnames or [])]
            if missing:
                raise ValueError(f"{path}: missing column(s) {', '.join(missing)}; expected the columns "
                                 "`craternav run` writes")
            return [{k: _cell(path, reader.line_num, k, v) for k, v in raw.items()} for raw in reader]
    except csv.Error as exc:
        raise ValueError(f"{path}: not a readable CSV file ({exc})") from None
    except UnicodeDecodeError as exc:  # a ValueError, but its message names no file
        raise ValueError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None


def _read_summary(path: Path) -> dict:
    """``summary.json``, checked for the kinds of the entries the report formats; ValueError naming the file."""
    summary = read_json_object(path)
    for key in ("all", "sun_elevation_15_60", "targets", "time_per_frame_s"):
        if not isinstance(summary.get(key, {}), dict):
            raise ValueError(f"{path}: {key}: expected an object, got {type(summary[key]).__name__}")
    numbers = {k: summary.get(k) for k in ("wall_s", "frames_per_s")}
    numbers.update({f"time_per_frame_s.{k}": v for k, v in summary.get("time_per_frame_s", {}).items()})
    for key, v in numbers.items():
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))):
            raise ValueError(f"{path}: {key}: expected a number or null, got {v!r}")
    return summary


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode()


def _scatter(rows, x, ys, xlabel, ylabel, title, logy=False):
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.6, 3.2))
    xs = np.array([r[x] for r in rows], float)
    for key, label in ys:
        vals = np.array([r.get(key, np.nan) for r in rows], float)
        ok = np.isfinite(vals)
        ax.plot(xs[ok], vals[ok], "o", ms=4, alpha=0.7, label=label)
    ax.set(xlabel=xlabel, ylabel=ylabel, title=title)
    if logy:
        ax.set_yscale("log")
    ax.grid(alpha=0.3)
    if len(ys) > 1:
        ax.legend(fontsize=8)
    return _png(fig)


def pose_rate_by(rows, key: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The fraction of frames with an accepted pose for each value of ``key`` (a ``results.csv`` column).

    Returns
    -------
    values, rate, count : ndarray
        The column's distinct finite values (sorted), the pose rate among their frames and the number of frames.
    """
    xs = np.array([r.get(key, np.nan) for r in rows], float)
    ok = np.array([bool(r.get("pose_ok")) for r in rows])
    finite = np.isfinite(xs)
    values, inverse, count = np.unique(xs[finite], return_inverse=True, return_counts=True)
    rate = np.bincount(inverse, weights=ok[finite], minlength=len(values)) / np.maximum(count, 1)
    return values, rate, count


def _rate_plot(rows, key, xlabel):
    """Pose rate against one column: failures, which the error plots cannot show, as a picture."""
    import matplotlib.pyplot as plt

    values, rate, count = pose_rate_by(rows, key)
    fig, ax = plt.subplots(figsize=(4.6, 3.2))
    ax.plot(values, rate, "o-", ms=5)
    for v, r, n in zip(values, rate, count):
        ax.annotate(str(n), (v, r), textcoords="offset points", xytext=(0, 6), ha="center", fontsize=7)
    ax.set(xlabel=xlabel, ylabel="frames with a pose", title="pose rate (frames per point above it)",
           ylim=(-0.05, 1.15))
    ax.grid(alpha=0.3)
    return _png(fig)


def _lighting_grid(rows):
    """Correct identifications for each sun elevation and azimuth, and the frames without a pose (x): where
    lighting breaks navigation."""
    import matplotlib.pyplot as plt

    el = np.array([r["sun_elevation_deg"] for r in rows], float)
    az = np.array([r["sun_azimuth_deg"] for r in rows], float)
    ids = np.array([r.get("n_correct_ids", np.nan) for r in rows], float)
    ok = np.array([bool(r.get("pose_ok")) for r in rows])
    sun = np.isfinite(el) & np.isfinite(az)
    el, az, ids, ok = el[sun], az[sun], ids[sun], ok[sun]
    els, azs = np.unique(el), np.unique(az)
    grid = np.full((len(els), len(azs)), np.nan)
    failed = np.zeros(grid.shape, bool)
    i, j = np.searchsorted(els, el), np.searchsorted(azs, az)
    for a, b in set(zip(i, j)):
        cell = (i == a) & (j == b)
        grid[a, b] = np.nanmean(np.where(ok[cell], ids[cell], 0.0))  # a frame without a pose identified nothing
        failed[a, b] = not ok[cell].all()
    fig, ax = plt.subplots(figsize=(4.6, 3.2))
    im = ax.imshow(grid, origin="lower", aspect="auto", cmap="viridis")
    fig.colorbar(im, ax=ax, label="correct identifications")
    ax.set_xticks(range(len(azs)), [f"{v:.0f}" for v in azs], fontsize=7)
    ax.set_yticks(range(len(els)), [f"{v:.0f}" for v in els], fontsize=7)
    fi, fj = np.nonzero(failed)
    ax.plot(fj, fi, "x", color="red", ms=8, mew=2)
    ax.set(xlabel="sun azimuth (deg)", ylabel="sun elevation (deg)", title="identifications; x: a frame without a pose")
    return _png(fig)


def _stage_times(rows):
    import matplotlib.pyplot as plt

    keys = [("t_render_s", "render"), ("t_detect_s", "detect"), ("t_identify_s", "identify + pose")]
    vals = [np.array([r.get(k, np.nan) for r in rows], float) for k, _ in keys]
    med = [float(np.median(v[np.isfinite(v)])) if np.isfinite(v).any() else 0.0 for v in vals]
    fig, ax = plt.subplots(figsize=(4.6, 3.2))
    ax.bar([label for _, label in keys], med, color=["#4c72b0", "#dd8452", "#55a868"])
    ax.set(ylabel="median seconds per frame", title="time per stage")
    return _png(fig)


#: The sample frames show rims of this diameter (px) and more: the size a run scores by default
#: (``[nav] min_truth_diameter_px``); the thousands of smaller ones would hide the image.
OVERLAY_MIN_DIAMETER_PX = 20.0
#: The sample frames' colours (OpenCV's BGR): the frame truth, the rims drawn on the DEM that it leaves out (flagged
#: obscured, or cut by the border: precision counts them too), and the detections on one of those rims or on none.
OVERLAY_COLOURS = {"frame truth": (60, 200, 60), "other drawn rim": (0, 170, 255),
                   "detection on a drawn rim": (230, 140, 40), "detection on none": (40, 40, 230)}
OVERLAY_LEGEND = ("green: the frame truth (the catalogue's surviving rims in view); orange, thin: the other rims drawn "
                  "on the DEM in view (flagged obscured, or cut by the border), which precision counts too; blue: "
                  "detections on a drawn rim; red: detections on none")


def display_rgb(image) -> np.ndarray:
    """A grayscale image as 8-bit BGR for drawing on: its 0.5-99.5 percentiles stretched to 0-255 (no-data black)."""
    import cv2

    img = np.asarray(image, dtype=np.float32)
    finite = np.isfinite(img)
    lo, hi = np.percentile(img[finite], [0.5, 99.5]) if finite.any() else (0.0, 1.0)
    grey = np.clip((np.where(finite, img, lo) - lo) / max(hi - lo, 1e-9) * 255, 0, 255).astype(np.uint8)
    return cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)


def draw_ellipses(rgb: np.ndarray, ellipses, colour, width: int = 2, min_diameter_px: float = 0.0) -> None:
    """Draw ``ellipses`` (rows of x, y, a, b, theta; pixels, radians) on the BGR image ``rgb`` in place; those
    smaller than ``min_diameter_px`` across are left out."""
    import cv2

    for x, y, a, b, th in np.asarray(ellipses, dtype=float).reshape(-1, 5):
        # OpenCV takes 32-bit integer pixels: a rim that far out is nowhere near the image anyway.
        if not np.all(np.isfinite([x, y, a, b, th])) or max(abs(x), abs(y), a) > 1e6 or 2 * a < min_diameter_px:
            continue
        cv2.ellipse(rgb, (int(round(x)), int(round(y))), (max(int(round(a)), 1), max(int(round(b)), 1)),
                    float(np.degrees(th)), 0, 360, colour, width, cv2.LINE_AA)


def _frame_overlay(frame_json: Path, min_diameter_px: float = OVERLAY_MIN_DIAMETER_PX) -> str:
    """A frame with its rims and detections drawn over it, as inline PNG (colours: :data:`OVERLAY_LEGEND`).

    Rims smaller than ``min_diameter_px`` are left out. A frame without its drawn rims (``craters_drawn``, from an
    earlier version's render) shows the frame truth alone, and its detections matched to that.
    """
    import warnings

    import cv2

    from craternav.nav.imageio import read_image

    from .pipeline import match_ellipses

    meta = read_frame_json(frame_json)
    try:
        img = read_image(frame_json.parent / meta["image"])
    except ValueError as exc:  # the page goes without this frame
        warnings.warn(f"{frame_json}: its image is left out of the report's sample frames ({exc})", stacklevel=2)
        return ""
    rgb = display_rgb(img)
    name = meta.get("craters_drawn")
    drawn_csv = frame_json.parent / name if isinstance(name, str) and name else None
    drawn = read_drawn_rims(drawn_csv) if drawn_csv is not None and drawn_csv.is_file() else None
    others = [ellipse for _, ellipse, surviving in drawn or () if not surviving]
    draw_ellipses(rgb, others, OVERLAY_COLOURS["other drawn rim"], 1, min_diameter_px)
    draw_ellipses(rgb, [c["ellipse"] for c in meta["craters"]], OVERLAY_COLOURS["frame truth"], 2, min_diameter_px)
    found = np.array(meta["detections"], float).reshape(-1, 5)
    rims = [e for _, e, _ in drawn] if drawn is not None else [c["ellipse"] for c in meta["craters"]]
    on_rim = np.zeros(len(found), bool)
    on_rim[match_ellipses(np.array(rims, float).reshape(-1, 5), found)[1]] = True
    for ok in (True, False):
        colour = OVERLAY_COLOURS["detection on a drawn rim" if ok else "detection on none"]
        draw_ellipses(rgb, found[on_rim == ok], colour, 2, min_diameter_px)
    scale = 512 / max(rgb.shape[:2])
    small = cv2.resize(rgb, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) if scale < 1 else rgb
    ok, buf = cv2.imencode(".png", small)
    return base64.b64encode(buf.tobytes()).decode() if ok else ""


def write_overlay(path, image, layers) -> Path:
    """Write ``image`` with ellipses drawn over it as an 8-bit PNG at ``path``, atomically: ``layers`` are
    ``(ellipses, name)`` pairs, drawn in order in the :data:`OVERLAY_COLOURS` of ``name``. What ``craternav detect
    --overlay`` and ``navigate --overlay`` show of an image without truth."""
    import cv2

    rgb = display_rgb(image)
    for ellipses, name in layers:
        draw_ellipses(rgb, ellipses, OVERLAY_COLOURS[name])
    ok, buf = cv2.imencode(".png", rgb)
    if not ok:
        raise OSError(f"{path}: could not encode the overlay as PNG")
    return atomic_write_bytes(path, buf.tobytes())


def _table(summary: dict) -> str:
    band = summary.get("sun_elevation_15_60", {})
    overall = summary.get("all", {})
    targets = summary.get("targets", {})

    def fmt(v):
        return "-" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))

    keys = ["frames", "pose_rate", "wrong_poses", "median_position_error_m", "median_position_error_pct_alt",
            "median_attitude_error_deg", "mean_recall", "mean_precision", "median_centre_rms_px"]
    # Without a frame at those elevations the band's figures do not exist (its pose rate is null, not 0): n/a.
    empty_band = not band.get("frames")
    body = "".join(f"<tr><td>{k}</td><td>{fmt(overall.get(k))}</td>"
                   f"<td>{'n/a' if empty_band and k != 'frames' else fmt(band.get(k))}</td>"
                   f"<td>{fmt(targets.get(k))}</td></tr>" for k in keys)
    return ("<table><tr><th>figure</th><th>all frames</th><th>sun elevation 15-60 deg</th><th>target</th></tr>"
            f"{body}</table>")


def write_report(out_dir: str | Path, *, sample_frames: int = 4) -> Path:
    """Write ``out_dir/report.html`` from ``summary.json``, ``results.csv`` and the frame files; returns its path."""
    out_dir = Path(out_dir)
    frames = frame_jsons(out_dir)
    for name in ("summary.json", "results.csv"):
        if not (out_dir / name).is_file():
            raise FileNotFoundError(f"{out_dir / name}: missing; run `craternav run` into {out_dir} first")
    import matplotlib

    matplotlib.use("Agg")
    summary = _read_summary(out_dir / "summary.json")
    rows = read_results(out_dir / "results.csv")
    err = [("position_error_pct_alt", "position error, % of altitude")]
    # Plotted against what the run varies: a column of one value would be a plot of one x.
    axes = [(key, label) for key, label in (("sun_elevation_deg", "sun elevation (deg)"),
                                            ("sun_azimuth_deg", "sun azimuth (deg)"), ("altitude_m", "altitude (m)"))
            if len(pose_rate_by(rows, key)[0]) > 1]
    plots = [_scatter(rows, key, err, label, "% of altitude", "position error") for key, label in axes]
    if axes:
        key, label = axes[0]
        plots += [_scatter(rows, key, [("attitude_error_deg", "attitude error, deg")], label, "deg", "attitude error"),
                  _scatter(rows, key, [("recall", "recall"), ("precision", "precision")], label, "fraction",
                           "detection")]
    plots += [_scatter(rows, "median_crater_px", err, "median diameter of the identified craters (px)",
                       "% of altitude", "error against crater size"), _stage_times(rows)]
    plots += [_rate_plot(rows, key, label) for key, label in axes]
    if {key for key, _ in axes} >= {"sun_elevation_deg", "sun_azimuth_deg"}:
        plots.append(_lighting_grid(rows))
    picks = [frames[i] for i in np.linspace(0, len(frames) - 1, min(sample_frames, len(frames))).astype(int)] \
        if frames else []
    overlays = [(p.stem, _frame_overlay(p)) for p in picks]
    failed = [r for r in rows if not r.get("pose_ok")]
    fail_rows = "".join(f"<tr><td>{int(r['frame'])}</td><td>{html.escape(str(r.get('status')))}</td></tr>"
                        for r in failed[:50])
    # An empty table reads as a broken report: say there are none, and that a long list is cut.
    fails = ("<p>none: every frame has a pose.</p>" if not failed else
             (f"<p>the first 50 of {len(failed)}.</p>" if len(failed) > 50 else "")
             + f"<table><tr><th>frame</th><th>status</th></tr>{fail_rows}</table>")
    timing = ', '.join(f'{k[2:-2]} {v:.3f}' for k, v in summary.get("time_per_frame_s", {}).items() if v is not None)
    wall, rate = summary.get("wall_s"), summary.get("frames_per_s")
    wall = "n/a" if wall is None else f"{wall:.1f} s"
    rate = "n/a" if rate is None else f"{rate:.2f}"
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>craternav: {html.escape(str(summary.get('scene', '')))}</title>
<style>body{{font-family:sans-serif;max-width:1100px;margin:auto;padding:1em}} table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:3px 8px;text-align:right}} img{{margin:4px}} .g{{display:flex;flex-wrap:wrap}}</style>
</head><body><h1>craternav report: {html.escape(str(summary.get('scene', '')))}</h1>
<p>seed {summary.get('seed')}, {summary.get('frames')} frames, {summary.get('failed_frames', 0)} failed,
wall time {wall} ({rate} frames/s); median seconds per frame: {html.escape(timing or 'n/a')}.</p>
{_table(summary)}
<h2>Pose rate, errors and detection</h2><div class="g">{''.join(f'<img src="data:image/png;base64,{p}">' for p in plots)}</div>
<h2>Sample frames</h2><p>{OVERLAY_LEGEND} (rims of {OVERLAY_MIN_DIAMETER_PX:g} px and more).</p>
<div class="g">{''.join(f'<figure><img src="data:image/png;base64,{b}"><figcaption>frame {s}</figcaption></figure>' for s, b in overlays if b)}</div>
<h2>Frames without a pose</h2>{fails}
</body></html>"""
    return atomic_write_bytes(out_dir / "report.html", page.encode())
