"""Terrain benchmark: time and peak memory of a 4096 x 4096 tile with >= 10,000 craters (issue 3).

Targets on the 2-core development machine: generation <= 30 s and <= 2 GB peak. Peak memory is the process's
maximum resident set size (``resource.getrusage``), interpreter and libraries included. The machine is shared, so
the CPU time of this process and the load average are printed beside the wall time. Writing the files (GeoTIFF,
CSVs, 16.8 M-vertex PLY, JSON) is timed too, for information.
"""

from __future__ import annotations

import os
import resource
import sys
import tempfile
import time

from craternav.terrain import TerrainParams, generate, write_terrain

TIME_TARGET_S = 30.0
MEMORY_TARGET_GB = 2.0
MIN_CRATERS = 10_000


def _peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20  # Linux reports KiB


def main() -> int:
    params = TerrainParams(size_px=4096, spacing_m=2.0, min_diameter_m=20.0)
    load = os.getloadavg()[0]
    t0, c0 = time.perf_counter(), time.process_time()
    tile = generate(params, seed=2026)
    t_gen, c_gen = time.perf_counter() - t0, time.process_time() - c0
    mem_gen = _peak_rss_gb()
    cat = tile.catalogue
    n = len(cat)
    print(f"tile {params.size_px} x {params.size_px} at {params.spacing_m:g} m, diameters "
          f"{params.diameter_range_m[0]:g}-{params.diameter_range_m[1]:g} m: {n} craters drawn, "
          f"{int(cat.surviving.sum())} surviving, {int(cat.destroyed.sum())} destroyed, {int(cat.erased.sum())} erased")
    ok_n = n >= MIN_CRATERS
    ok_t = t_gen <= TIME_TARGET_S
    ok_m = mem_gen <= MEMORY_TARGET_GB
    print(f"craters:         {n:10d}     target >= {MIN_CRATERS}   {'ok' if ok_n else 'MISSED'}")
    print(f"generate time:   {t_gen:10.2f} s   target <= {TIME_TARGET_S:g} s    {'ok' if ok_t else 'MISSED'}"
          f"   (CPU {c_gen:.2f} s; load average {load:.1f} on {os.cpu_count()} cores at the start)")
    print(f"generate peak:   {mem_gen:10.2f} GB  target <= {MEMORY_TARGET_GB:g} GB    {'ok' if ok_m else 'MISSED'}")
    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        write_terrain(tile, out)
        t_write = time.perf_counter() - t0
    print(f"write_terrain:   {t_write:10.2f} s   (no target; peak so far {_peak_rss_gb():.2f} GB)")
    return 0 if ok_n and ok_t and ok_m else 1


if __name__ == "__main__":
    sys.exit(main())
