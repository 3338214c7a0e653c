"""End to end on scenes/default.toml: accuracy against the targets of the loop issue, and frames per second."""

import tempfile
import time
from pathlib import Path

from craternav.scenes.runner import run_scene

SCENE = Path(__file__).resolve().parents[1] / "scenes" / "default.toml"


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


if __name__ == "__main__":
    main()
