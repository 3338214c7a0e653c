"""End to end on scenes/default.toml: accuracy against the targets of the loop issue, and frames per second; then
scenes/descent.toml (8000 m to 500 m), lost in space in every frame and tracked."""

import csv
import tempfile
import time
from pathlib import Path

from craternav.scenes.runner import run_scene

SCENE = Path(__file__).resolve().parents[1] / "scenes" / "default.toml"
DESCENT = SCENE.with_name("descent.toml")


def main():
    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        s = run_scene(SCENE, out, progress=False, report=True)
        wall = time.perf_counter() - t0
    band, t = s["sun_elevation_15_60"], s["time_per_frame_s"]

    def show(name, value, target, fmt="{:.3f}"):
        shown = "n/a" if value is None else fmt.format(value)
        print(f"  {name:<44} {shown:>10}   target {target}")

    print(f"default scene: {s['frames']} frames (1024 x 1024, 16 spp), {s['failed_frames']} failed, wall {wall:.1f} s")
    show("pose rate, sun elevation 15-60 deg", band["pose_rate"], ">= 0.95")
    show("median position error, % of altitude", band["median_position_error_pct_alt"], "<= 0.5")
    show("median attitude error, deg", band["median_attitude_error_deg"], "<= 0.1")
    show("wrong poses accepted", s["all"]["wrong_poses"], "0", "{:d}")
    show("detection recall (>= 20 px), mean", band["mean_recall"], ">= 0.9")
    show("detection precision (>= 20 px), mean", band["mean_precision"], ">= 0.95")
    for key in ("t_render_s", "t_detect_s", "t_identify_s", "t_total_s"):
        show(f"median {key[2:-2]} s/frame", t[key], "")
    fps = 1.0 / t["t_total_s"] if t["t_total_s"] else None
    show("frames per second, whole loop (per frame)", fps, ">= 0.5")
    show("frames per second, incl. terrain and writing", s["frames"] / wall, "")
    descent()


def descent():
    """The descent scene lost in space, then tracked (``[nav] prior = "previous"``, its default 50 m and 1 deg): the
    frames posed, the wrong poses and the altitudes without a pose."""
    text = DESCENT.read_text()
    assert "[nav]" not in text, f"{DESCENT}: expected no [nav] table, to add the tracked run's"
    with tempfile.TemporaryDirectory() as out:
        tracked = Path(out) / "descent_tracked.toml"
        tracked.write_text(text + '\n[nav]\nprior = "previous"\n')
        for name, scene in (("lost in space", DESCENT), ("tracked", tracked)):
            run_scene(scene, Path(out) / name, progress=False, report=False)
            with open(Path(out) / name / "results.csv", newline="") as fh:
                rows = list(csv.DictReader(fh))
            posed = [r for r in rows if r["pose_ok"] == "True"]
            errors = sorted(float(r["position_error_pct_alt"]) for r in posed) or [float("nan")]
            missed = ", ".join(f"{float(r['altitude_m']):.0f} m" for r in rows if r["pose_ok"] != "True")
            print(f"descent 8000 m to 500 m, {name}: {len(posed)} of {len(rows)} frames posed, "
                  f"{sum(r['wrong_pose'] == 'True' for r in rows)} wrong, {sum(r['mode'] == 'prior' for r in posed)} "
                  f"in prior mode; position error median {errors[len(errors) // 2]:.3f} % of altitude, max "
                  f"{errors[-1]:.3f} %" + (f"; no pose at {missed}" if missed else ""))


if __name__ == "__main__":
    main()
