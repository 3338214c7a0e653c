"""The ``craternav`` command: terrain, render, detect, adapt, catalogue, navigate, run, report, coco, dataset and
study.

Every command prints one clear line and exits with status 2 on bad input, never a traceback.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
from pathlib import Path

__all__ = ["main"]


def _number(convert, ok, expected: str):
    """An argparse type that converts, checks and names what it expected."""
    def parse(text: str):
        try:
            value = convert(text)
        except ValueError:
            value = None
        if value is None or not ok(value):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
        return value
    return parse


def _input_file(text: str) -> Path:
    """An argparse type: a file that exists (named in the option's error, before any work)."""
    if not Path(text).is_file():
        raise argparse.ArgumentTypeError(f"expected an existing file, got {text!r}"
                                         + (" (a folder)" if Path(text).is_dir() else ""))
    return Path(text)


def _writable_place(path: Path) -> None:
    """Raise argparse's error where ``path`` (a file or folder to be made) cannot be made: its nearest existing
    folder above is a file, or cannot be written in."""
    above = path.parent
    while not above.exists() and above != above.parent:
        above = above.parent
    if not above.is_dir():
        raise argparse.ArgumentTypeError(f"expected a place to write, got {str(path)!r}: {str(above)!r} is a file")
    try:  # the file system's word, not only the permission bits (root may write anywhere they say, /proc aside)
        tempfile.TemporaryFile(dir=above).close()
    except OSError as exc:
        raise argparse.ArgumentTypeError(f"expected a place to write, got {str(path)!r}: cannot write in "
                                         f"{str(above)!r} ({exc.strerror or exc})") from None


def _output_folder(text: str) -> Path:
    """An argparse type: a folder to write into (made where missing), not an existing file."""
    if not text:
        raise argparse.ArgumentTypeError("expected a folder, got ''")
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"expected a folder, got the file {text!r}")
    _writable_place(path)
    return path


def _output_file(text: str) -> Path:
    """An argparse type: a file to write (its folder made where missing), not an existing folder."""
    path = Path(text)
    if not text or path.is_dir() or text.endswith(("/", os.sep)):
        raise argparse.ArgumentTypeError(f"expected a file name, got the folder {text!r}")
    _writable_place(path)
    return path


def _output_file_or_folder(text: str) -> str:
    """An argparse type for detect's and navigate's ``--out``: a file for one image, a folder for several, kept as
    written (a trailing separator says folder); :func:`_outputs` decides."""
    if not text:
        raise argparse.ArgumentTypeError("expected a file or folder name, got ''")
    _writable_place(Path(text))
    return text


def _not_inputs(outs, *inputs, option: str = "--out") -> None:
    """Refuse outputs (those of ``option``) that are one of the command's input files: writing one would destroy
    it."""
    given = {Path(p).resolve() for p in inputs if p is not None}
    for out in outs:
        if Path(out).resolve() in given:
            raise ValueError(f"{option}: {out} is one of this command's inputs, which writing it would destroy; "
                             f"give another name")


def _not_others(outs, kind: str, ours, option: str = "--out") -> None:
    """Refuse outputs (those of ``option``) that exist as files of another kind than the ``kind`` this command writes
    (``ours(path)`` false): a frame's truth, a catalogue, a run's results. Its own earlier output it replaces."""
    for out in map(Path, outs):
        if out.is_file() and not ours(out):
            raise ValueError(f"{option}: {out} exists and is no {kind}, which writing it would destroy; give another "
                             f"name")


def _starts_with(header: str):
    """``ours`` for :func:`_not_others`: a text file whose first line starts with ``header``."""
    def ours(path: Path) -> bool:
        try:
            with path.open(encoding="utf-8") as fh:
                return fh.readline().startswith(header)
        except (OSError, UnicodeDecodeError):
            return False
    return ours


def _json_with(*keys: str):
    """``ours`` for :func:`_not_others`: a JSON object with all of ``keys``."""
    from .io import read_json_object

    def ours(path: Path) -> bool:
        try:
            return all(k in read_json_object(path) for k in keys)
        except ValueError:
            return False
    return ours


def _npz_with(*keys: str):
    """``ours`` for :func:`_not_others`: a numpy ``.npz`` archive with all of ``keys``."""
    import zipfile

    import numpy as np

    def ours(path: Path) -> bool:
        try:
            with np.load(path, allow_pickle=False) as z:
                return all(k in z.files for k in keys)
        except (OSError, ValueError, EOFError, TypeError, zipfile.BadZipFile):  # TypeError: a .npy, one array
            return False
    return ours


def _scheduler_address(text: str) -> str:
    """An argparse type: a Dask scheduler's address, ``tcp://HOST:PORT``."""
    from urllib.parse import urlsplit

    try:
        parts = urlsplit(text)
        ok = parts.scheme == "tcp" and bool(parts.hostname) and parts.port is not None
    except ValueError:  # a port that is not a number
        ok = False
    if not ok:
        raise argparse.ArgumentTypeError(f"expected tcp://HOST:PORT, got {text!r}")
    return text


_positive_int = _number(int, lambda v: v >= 1, "a positive integer")
_nonneg_int = _number(int, lambda v: v >= 0, "a non-negative integer")
_positive_float = _number(float, lambda v: 0 < v < float("inf"), "a positive number")
_finite_float = _number(float, lambda v: abs(v) < float("inf"), "a finite number")


def _cmd_terrain(args) -> int:
    from .config import SceneError, load_scene
    from .pipeline import prepare_terrain

    scene = load_scene(args.scene)
    options = {"size_px": ("--size", args.size), "spacing_m": ("--spacing", args.spacing)}
    overrides = {k: v for k, (_, v) in options.items() if v is not None}
    try:
        params = dataclasses.replace(scene.terrain, **overrides)
    except (TypeError, ValueError) as exc:
        # Name the option where it is the one refused, else the scene's key, as loading the scene would.
        name, _, what = str(exc).partition(": ")
        if name in overrides:
            raise ValueError(f"{options[name][0]}: {what}") from None
        given = " and ".join(f"{options[k][0]} {v:g}" for k, v in overrides.items())
        raise SceneError(f"{args.scene}: [terrain] {exc}" + (f" (with {given})" if given else "")) from None
    prepare_terrain(scene, Path(args.out), seed=args.seed, params=params)
    print(f"wrote {args.out}/dem.tif, craters.csv, craters_all.csv, terrain.ply, terrain.json, hillshade.png")
    return 0


def _cmd_render(args) -> int:
    from .runner import run_scene

    summary = run_scene(args.scene, args.out, frames=args.frames, navigate=False, workers=args.workers,
                        scheduler=args.scheduler, progress=not args.quiet)
    failed = summary["failed_frames"]
    print(f"wrote {summary['frames'] - failed} frames to {Path(args.out) / 'frames'}"
          + (f" ({failed} failed; their errors: {Path(args.out) / 'results.csv'})" if failed else ""))
    return 1 if summary["failed_frames"] else 0


def _cmd_run(args) -> int:
    from .config import scene_kind
    from .runner import run_scene

    if scene_kind(args.scene) == "montecarlo":
        if args.frames is not None:
            raise ValueError(f"--frames: {args.scene} is a Monte Carlo study, of trials rather than frames; "
                             f"give their number with craternav study montecarlo --trials N")
        if args.scheduler:
            raise ValueError(f"--scheduler: {args.scene} is a Monte Carlo study, whose trials run in this "
                             f"machine's processes (--workers N); give no scheduler")
        args.trials, args.seed = None, None
        return _cmd_study(args)

    summary = run_scene(args.scene, args.out, frames=args.frames, workers=args.workers, scheduler=args.scheduler,
                        progress=not args.quiet)
    band = summary["sun_elevation_15_60"]
    rate = band["pose_rate"]
    failed = summary["failed_frames"]
    # A frame that failed (its error is in results.csv) is not a frame without a pose: say so.
    failures = f", {failed} failed (their errors: {Path(args.out) / 'results.csv'})" if failed else ""
    rate = "n/a (none)" if rate is None else f"{rate:.0%}"
    print(f"{summary['frames']} frames, pose in {rate} of those at sun elevation 15-60 deg, "
          f"{summary['all']['wrong_poses']} wrong poses{failures}; report: {summary.get('report')}")
    return 1 if failed else 0


def _cmd_report(args) -> int:
    from .report import write_report

    print(write_report(args.dir))
    return 0


def _cmd_dataset(args) -> int:
    import json

    from .dataset import build_dataset

    path = build_dataset(args.scene, args.out, args.frames, workers=args.workers, scheduler=args.scheduler,
                         progress=not args.quiet)
    index = json.loads(path.read_text())
    failed = len(index["failed"])
    print(f"{len(index['frames'])} of {index['frames_requested']} frames"
          + (f" ({failed} failed this time: their errors are in it)" if failed else "") + f" -> {path}")
    return 1 if failed else 0


def _detector_overrides(args) -> dict:
    """The DetectorParams fields given on the command line (--min-diameter, --min-score, --max-candidates)."""
    given = (("min_diameter_px", args.min_diameter), ("min_score", args.min_score),
             ("max_candidates", args.max_candidates))
    return {k: v for k, v in given if v is not None}


def _image_sun(args, K=None, R_cw=None, t_cw=None) -> float | None:
    """``--sun-azimuth`` (CONTRACT.md's azimuth: deg clockwise from north towards east) as the detector's image
    direction towards the Sun (deg from +u towards +v): through the camera's attitude where ``K``, ``R_cw`` and
    ``t_cw`` give it (navigate's prior), else on an image taken north up (north -v, east +u), as orbital map
    tiles are; None where the option is not given (the detector estimates it)."""
    if args.sun_azimuth is None:
        return None
    if R_cw is None:
        return (args.sun_azimuth - 90.0 + 180.0) % 360.0 - 180.0
    import math

    from craternav.nav.detect import image_sun_azimuth_deg

    az = math.radians(args.sun_azimuth)
    centre = -R_cw.T @ t_cw
    axis = R_cw[2]  # the optical axis in the world
    # The direction at the ground point on the optical axis (z = 0); 1 m ahead where the axis misses the ground.
    ahead = -centre[2] / axis[2] if axis[2] < -1e-3 and centre[2] > 0 else 1.0
    return image_sun_azimuth_deg([math.sin(az), math.cos(az), 0.0], K, R_cw, t_cw, centre + ahead * axis)


def _detections(args, path: Path, image, sun_image_deg: float | None):
    """The illumination detector's craters in ``image`` (read from ``path``) with the command line's options and
    the image direction towards the Sun (:func:`_image_sun`); an image with nothing to find gets a one-line
    note."""
    import warnings

    import numpy as np

    from craternav.nav.detect import detect_craters

    valid = np.asarray(image)[np.isfinite(image)]
    if valid.size == 0 or valid.min() == valid.max():
        print(f"craternav: note: {path}: the image is constant or all no-data, so it shows no craters",
              file=sys.stderr)

    # Every image's notes (main prints warnings as notes), not only the first one's.
    with warnings.catch_warnings():
        warnings.simplefilter("always", RuntimeWarning)
        return detect_craters(image, sun_azimuth_image_deg=sun_image_deg, method=args.method,
                              verifier=args.verifier, **_detector_overrides(args))


def _detector_options(parser, min_score: bool = True, prior: bool = False) -> None:
    parser.add_argument("--sun-azimuth", type=_finite_float, metavar="DEG",
                        help="the Sun's azimuth, deg clockwise from north towards east (a frame's "
                             "sun_azimuth_deg); north is taken as the image's top, east on its right%s; estimated "
                             "from the image when left out"
                             % (", or where the prior's attitude (--prior, --track) puts them" if prior else ""))
    parser.add_argument("--min-diameter", type=_number(float, lambda v: 4 <= v < float("inf"), "a diameter >= 4 px"),
                        metavar="PX", help="smallest rim diameter searched for (default 16, at least 4)")
    if min_score:
        parser.add_argument("--min-score", type=_number(float, lambda v: 0 <= v <= 1, "a value in [0, 1]"),
                            metavar="P",
                            help="smallest verifier probability accepted, 0-1 (default 0.7; 0.5 for an adapted "
                                 "verifier)")
    parser.add_argument("--max-candidates", type=_positive_int, metavar="N",
                        help="blob candidates fitted in the whole image (default 600, for 1024 x 1024 px)")


def _read_images(paths: list[Path]):
    """``(path, image)`` for each of ``paths`` in order, read one at a time when asked for. Where one of several
    is damaged past its header, its one-line error is printed and its image is None, so that the others still get
    their results (the command then exits 1); one image's error stops the command."""
    from tqdm import tqdm

    from craternav.nav.imageio import read_image

    for path in paths:
        try:
            yield path, read_image(path)
        except ValueError as exc:
            if len(paths) == 1:
                raise
            tqdm.write(f"craternav: error: {exc}", file=sys.stderr)
            yield path, None


def _cmd_detect(args) -> int:
    from tqdm import tqdm

    from craternav.nav.adapt import rescale_rims, wall_rims
    from craternav.nav.detections import write_detections_csv
    from craternav.nav.imageio import check_image_file

    from .report import write_overlay

    if args.method == "edge_drawing":
        for option, value in (("--verifier", args.verifier), ("--min-score", args.min_score),
                              ("--max-candidates", args.max_candidates)):
            if value is not None:
                raise ValueError(f"{option}: the edge_drawing baseline has no verifier, score or candidate budget "
                                 f"(it takes --min-diameter and --sun-azimuth); leave it out, or give "
                                 f"--method illumination")
    outs = _outputs(args.image, args.out, ".csv")
    _not_inputs(outs, *args.image, args.verifier)
    _not_others(outs, "detections CSV", _starts_with("x,y,a,b,theta"))
    _overlays_checked(args, outs, *args.image, args.verifier)
    for image in args.image:  # every image's format, before the first is worked on
        check_image_file(image)
    # One image at a time, in order: the detector's model and threads stay loaded across them, and every CSV
    # written is whole.
    done = 0
    for (path, image), out in tqdm(zip(_read_images(args.image), outs), total=len(outs), desc="detect",
                                   unit="image", disable=len(outs) == 1):
        if image is None:
            _drop_stale(out)
            continue
        detections = _detections(args, path, image, _image_sun(args))
        if args.rims == "wall":
            detections = wall_rims(image, detections)
        if args.rim_scale != 1.0:
            detections = rescale_rims(detections, args.rim_scale)
        # As the other commands' --out folders: created where missing.
        out.parent.mkdir(parents=True, exist_ok=True)
        write_detections_csv(out, detections)
        if args.overlay:
            write_overlay(out.with_suffix(".png"), image, [(detections.ellipses, "detection on a drawn rim")])
        done += 1
        if len(outs) == 1:
            drawn = f" (drawn: {out.with_suffix('.png')})" if args.overlay else ""
            print(f"{len(detections.ellipses)} craters -> {out}{drawn}")
    if len(outs) > 1:
        unread = f" ({len(outs) - done} could not be read)" if done < len(outs) else ""
        print(f"{done} of {len(outs)} images{unread} -> {Path(args.out)}/")
    return 0 if done == len(outs) else 1


def _overlays_checked(args, outs: list[Path], *inputs) -> None:
    """With ``--overlay``, refuse overlays (each ``out``'s name with ``.png``) that would take the place of an output
    or an input."""
    if not args.overlay:
        return
    overlays = [out.with_suffix(".png") for out in outs]
    if any(overlay == out for overlay, out in zip(overlays, outs)):
        raise ValueError(f"--overlay: expected --out to name no PNG ({args.out!r}): the overlay goes beside it, "
                         f"as .png")
    _not_inputs(overlays, *inputs, option="--overlay")
    _not_others(overlays, "overlay (an 8-bit colour PNG)", _colour_png, option="--overlay")


def _colour_png(path: Path) -> bool:
    """``ours`` for :func:`_not_others`: an 8-bit RGB PNG, as overlays are (a frame is 16-bit gray)."""
    from .io import png_header

    try:
        return png_header(path)[2:] == (8, 2)
    except (OSError, ValueError):
        return False


def _drop_stale(out: Path) -> None:
    """Remove an earlier run's output for an image that could not be read now: beside this run's outputs it would
    read as its own (an existing output is of this command's kind: :func:`_not_others`)."""
    out.unlink(missing_ok=True)


def _outputs(images: list[Path], out: str, suffix: str) -> list[Path]:
    """Where ``craternav detect`` (``suffix`` ".csv") or ``navigate`` (".json") writes each image's result: ``out``
    itself for one image, ``out/STEM{suffix}`` for several or where ``out`` is a folder (an existing one, or a
    name ending in a separator), whose names must then differ."""
    folder = Path(out)
    if len(images) == 1 and not (folder.is_dir() or out.endswith(("/", os.sep))):
        return [folder]
    if folder.is_file() or (len(images) > 1 and folder.suffix.lower() == suffix):
        raise ValueError(f"--out: expected a folder for {len(images)} images, got the file name {out!r}")
    outs = [folder / f"{image.stem}{suffix}" for image in images]
    seen: dict[Path, Path] = {}
    for image, o in zip(images, outs):
        if o in seen:
            raise ValueError(f"{image}: its {o.suffix[1:].upper()} would overwrite that of {seen[o]} ({o.name}); "
                             f"give images of different names")
        seen[o] = image
    return outs


def _cmd_adapt(args) -> int:
    from craternav.nav.adapt import adapt_verifier
    from craternav.nav.detect import DetectorParams
    from craternav.nav.detections import read_labels_csv
    from craternav.nav.imageio import read_image
    from craternav.nav.verifier import save_verifier

    _not_inputs([args.out], args.image, args.labels)
    _not_others([args.out], "verifier model", _npz_with("weights", "feature_names"))
    image = read_image(args.image)
    centres, diameters = read_labels_csv(args.labels)
    if len(diameters) == 0:
        raise ValueError(f"{args.labels}: expected at least one labelled crater (a row of x,y,diameter), got none")
    try:
        model = adapt_verifier(image, centres, diameters, _image_sun(args),
                               params=DetectorParams(**_detector_overrides(args)))
    except ValueError as exc:  # the image shows no craters, or the labels match none (or all) of its candidates
        raise ValueError(f"{args.image} with {args.labels}: {exc}") from None
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    save_verifier(args.out, model)
    same = f" --min-diameter {args.min_diameter:g}" if args.min_diameter is not None else ""
    print(f"verifier adapted to {len(diameters)} labelled craters (rim scale x {model.rim_scale:.3f}) -> {args.out}; "
          f"use it with craternav detect --verifier {args.out} --min-score 0.5{same}")
    return 0


def _cmd_catalogue(args) -> int:
    import math

    import numpy as np

    from craternav.nav.catalogue import (BODY_RADII_M, MAX_SITE_ANGLE_DEG, catalogue_from_latlon, read_latlon_csv,
                                         write_catalogue_csv)

    if not -90.0 <= args.site[0] <= 90.0:
        raise ValueError(f"--site: expected a latitude in [-90, 90] deg, got {args.site[0]:g}")
    radius_m = BODY_RADII_M[args.body] if args.body else 1000.0 * args.body_radius_km
    reach_km = radius_m * math.radians(MAX_SITE_ANGLE_DEG) / 1000.0
    if args.within_km > reach_km:
        raise ValueError(f"--within-km: expected at most {reach_km:.0f} km ({MAX_SITE_ANGLE_DEG:g} deg of arc, "
                         f"beyond which a rim is seen too obliquely), got {args.within_km:g}")
    if len(set(args.columns)) < 4:
        raise ValueError(f"--columns: expected four different columns (id, latitude, longitude, diameter), got "
                         f"{' '.join(args.columns)}")
    _not_inputs([args.out], args.table)
    ids, lat, lon, diameter_m = read_latlon_csv(args.table, tuple(args.columns))
    try:
        cat = catalogue_from_latlon(lat, lon, diameter_m, *args.site, radius_m, ids=ids,
                                    max_distance_m=1000.0 * args.within_km)
    except ValueError as exc:
        raise ValueError(f"{args.table}: {exc}") from None
    site = f"({args.site[0]:g}, {args.site[1]:g}) deg"
    if len(cat) == 0:
        raise ValueError(f"{args.table}: expected craters within {args.within_km:g} km of {site}, "
                         f"got none of {len(ids)}")
    kept = np.isin(ids, cat.ids)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_catalogue_csv(args.out, cat, {"lat_deg": lat[kept], "lon_deg": lon[kept]})
    print(f"{len(cat)} of {len(ids)} craters within {args.within_km:g} km of {site}, in the site's "
          f"frame (x east, y north, z up, m) -> {args.out}")
    return 0


def _cmd_coco(args) -> int:
    from .coco import write_coco

    if args.out is not None and args.out.resolve().parent == (args.dir / "frames").resolve():
        raise ValueError(f"--out: {args.out} lies among the frames it labels; give a name outside {args.dir}/frames")
    _not_others([args.out or args.dir / "coco.json"], "COCO JSON", _json_with("images", "annotations"))

    path, images, annotations = write_coco(args.dir, rims=args.rims, min_diameter_px=args.min_diameter,
                                           out=args.out)
    print(f"{annotations} {args.rims} rims in {images} images -> {path}")
    return 0


def _json_matrix(path: Path, obj: dict, key: str, shape: tuple[int, ...]):
    """``obj[key]`` as a finite float array of ``shape``, or a ValueError naming the file, key and shape."""
    import numpy as np

    try:
        value = np.array(obj[key], dtype=float)
    except KeyError:
        raise ValueError(f"{path}: expected the key {key!r}, which is missing") from None
    except (TypeError, ValueError):
        value = None
    if value is None or value.shape != shape or not np.all(np.isfinite(value)):
        raise ValueError(f"{path}: key {key!r}: expected a finite {' x '.join(map(str, shape))} array of numbers, "
                         f"got {obj[key]!r:.60}")
    return value


def _pinhole_K(path: Path):
    """The intrinsic matrix ``K`` of a camera JSON: a pinhole camera's, ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]``
    with fx, fy > 0 (up to scale), or a ValueError naming the file and key."""
    from craternav.nav.types import intrinsic_matrix

    from .io import read_json_object

    K = _json_matrix(path, read_json_object(path), "K", (3, 3))
    if not (K[2, 2] > 0 and K[0, 0] > 0 and K[1, 1] > 0 and K[1, 0] == K[2, 0] == K[2, 1] == 0):
        raise ValueError(f"{path}: key 'K': expected a pinhole camera's [[fx, s, cx], [0, fy, cy], [0, 0, 1]] "
                         f"with fx, fy > 0, got {K.tolist()}")
    try:  # the pose solvers' check, before any work
        return intrinsic_matrix(K)
    except ValueError as exc:
        raise ValueError(f"{path}: key 'K': {exc.args[0].removeprefix('K: ')}") from None


def _cmd_navigate(args) -> int:
    import itertools
    import math

    import numpy as np
    from pydantic import ValidationError

    from craternav.nav.catalogue import read_catalogue_csv
    from craternav.nav.detect import DetectorParams
    from craternav.nav.identify import CatalogueIndex, PosePrior, identify, tracking_prior
    from craternav.nav.imageio import check_image_file
    from craternav.nav.types import Camera

    from .config import NavSpec
    from .io import read_json_object, write_json
    from .report import write_overlay

    # Unset options take the loop's defaults, and set ones its keys' limits, so that the command and a scene
    # identify alike.
    options = {"prior_position_sigma_m": "--prior-position-sigma", "prior_attitude_sigma_deg": "--prior-attitude-sigma"}
    given = {key: getattr(args, option[2:].replace("-", "_")) for key, option in options.items()}
    try:
        loop = NavSpec(**{key: value for key, value in given.items() if value is not None})
    except ValidationError as exc:
        first = exc.errors()[0]
        raise ValueError(f"{options[first['loc'][0]]}: {first['msg'].replace('Input should be', 'expected', 1)}, "
                         f"got {first['input']:g}") from None
    sig_p, sig_a = loop.prior_position_sigma_m, math.radians(loop.prior_attitude_sigma_deg)
    outs = _outputs(args.image, args.out, ".json")
    inputs = (*args.image, args.catalogue, args.camera, args.prior, args.verifier)
    _not_inputs(outs, *inputs)
    _not_others(outs, "pose JSON of craternav navigate", _json_with("status", "catalogue"))
    _overlays_checked(args, outs, *inputs)
    for image in args.image:  # every image's format, before the catalogue index is built
        check_image_file(image)
    # Read one at a time, the first before the index is built (where it is the only one and damaged past its header,
    # it stops the command before that work).
    images = _read_images(args.image)
    first = next(images)
    catalogue = read_catalogue_csv(args.catalogue)
    K = None if args.camera is None else _pinhole_K(args.camera)
    prior = None
    if args.prior is not None:
        obj = read_json_object(args.prior)
        if "R_cw" in obj and obj["R_cw"] is None:  # a POSE.json of an image that got none
            raise ValueError(f"{args.prior}: expected a pose prior, but it holds no pose ({obj.get('reason')})")
        R, t = _json_matrix(args.prior, obj, "R_cw", (3, 3)), _json_matrix(args.prior, obj, "t_cw", (3,))
        given = obj.get("covariance") is not None
        cov = _json_matrix(args.prior, obj, "covariance", (6, 6)) if given else None
        try:
            prior = (PosePrior(R_cw=R, t_cw=t, covariance=cov) if given else
                     PosePrior(R_cw=R, t_cw=t, position_sigma_m=sig_p, attitude_sigma_rad=sig_a))
        except ValueError as exc:
            raise ValueError(f"{args.prior}: {exc}") from None
    # The index takes seconds for a large catalogue: built once, for every image, when the other inputs (and the
    # first image) have been checked.
    try:
        index = CatalogueIndex(catalogue)
    except ValueError as exc:  # the catalogue read, but it cannot be matched against (too few craters)
        raise ValueError(f"{args.catalogue}: {exc}") from None
    min_score = loop.identify_min_score if args.identify_min_score is None else args.identify_min_score
    step = np.diag([sig_p**2] * 3 + [sig_a**2] * 3)
    smallest = DetectorParams(**_detector_overrides(args)).min_diameter_px  # the overlays' rims: the detector's search
    track, unread = [], 0
    for i, ((path, image), out) in enumerate(zip(itertools.chain([first], images), outs)):
        if image is None:
            unread += 1
            _drop_stale(out)
            continue
        if args.track and track:
            prior = tracking_prior(track, i, step)
        K_i = K if K is not None else Camera.from_fov(image.shape[1], image.shape[0], args.fov_deg).K
        attitude = () if prior is None else (K_i, prior.R_cw, prior.t_cw)
        detections = _detections(args, path, image, _image_sun(args, *attitude))
        ident = identify(detections, index, K_i, prior=prior, min_score=min_score,
                         image_size=(image.shape[1], image.shape[0]))
        pose = ident.pose
        out.parent.mkdir(parents=True, exist_ok=True)
        write_json(out, {
            "image": str(path), "catalogue": str(args.catalogue), "K": K_i, "status": ident.status,
            "reason": ident.reason, "mode": ident.mode,
            "R_cw": None if pose is None else pose.R, "t_cw": None if pose is None else pose.t,
            "position": None if pose is None else pose.position,
            "covariance": None if pose is None else pose.covariance,
            "detections": len(detections.ellipses),
            "craters": [{"id": cid, "detection": d, "ellipse": detections.ellipses[d]}
                        for d, cid in ident.matches.items()],
        })
        if args.overlay:
            matched = np.isin(np.arange(len(detections.ellipses)), list(ident.matches))
            rims = np.zeros((0, 5)) if pose is None else _rims_in_view(catalogue, K_i, pose, image.shape, smallest)
            write_overlay(out.with_suffix(".png"), image, [
                (rims, "frame truth"), (detections.ellipses[matched], "detection on a drawn rim"),
                (detections.ellipses[~matched], "detection on none")])
        name = "" if len(outs) == 1 else f"{path.name}: "
        if pose is None:
            print(f"{name}no pose: {ident.reason} -> {out}")
            continue
        track.append((i, pose))
        x, y, z = pose.position
        print(f"{name}pose from {len(ident.matches)} of {len(detections.ellipses)} detected craters "
              f"({ident.mode.replace('_', ' ')}): position ({x:.1f}, {y:.1f}, {z:.1f}) m -> {out}")
    if len(outs) > 1:
        print(f"{len(track)} of {len(outs)} images posed{f' ({unread} could not be read)' if unread else ''} "
              f"-> {Path(args.out)}/")
    return 0 if len(track) == len(outs) else 1


def _rims_in_view(catalogue, K, pose, shape, min_diameter_px: float):
    """The catalogue's rims as the pose projects them: those at least ``min_diameter_px`` across whose centre falls
    in an image of ``shape``."""
    from craternav.nav.raster import in_image

    E, ok = catalogue.project(K, pose.R, pose.t)
    ok &= in_image(E[:, 0], E[:, 1], shape[:2]) & (2 * E[:, 2] >= min_diameter_px)
    return E[ok]


def _cmd_study(args) -> int:
    from .montecarlo import run_study

    summary = run_study(args.scene, args.out, trials=args.trials, seed=args.seed, workers=args.workers,
                        progress=not args.quiet)
    print(f"wrote {args.out}/summary.json ({len(summary.get('conditions', summary))} conditions)")
    return 0


def _version() -> str:
    import importlib.metadata as md

    try:
        return md.version("craternav")
    except md.PackageNotFoundError:
        return "unknown (not installed)"


class _Parser(argparse.ArgumentParser):
    """argparse with its errors on one line (CONTRACT.md), pointing to ``--help`` instead of printing the usage;
    its subcommands' parsers are of this class too."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="craternav", description="Rendered-terrain crater navigation simulator.")
    p.add_argument("--version", action="version", version=f"craternav {_version()}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def scene_cmd(name, help_, fn, frames=False, parallel=False):
        sp = sub.add_parser(name, help=help_)
        sp.add_argument("scene", type=Path, metavar="SCENE.toml")
        sp.add_argument("--out", type=_output_folder, required=True, metavar="DIR")
        if frames:
            sp.add_argument("--frames", type=_positive_int, metavar="N",
                            help="only the scene's first N frames (all when N is more)")
        if parallel:
            sp.add_argument("--workers", type=_positive_int, metavar="N", help="local worker processes")
            sp.add_argument("--scheduler", type=_scheduler_address, metavar="tcp://HOST:PORT",
                            help="run frames on this Dask cluster")
            sp.add_argument("--quiet", action="store_true", help="no progress bar")
        sp.set_defaults(fn=fn)
        return sp

    t = scene_cmd("terrain", "generate the DEM, crater catalogue and mesh", _cmd_terrain)
    t.add_argument("--seed", type=_nonneg_int, help="the terrain's seed instead of the scene's")
    t.add_argument("--size", type=_positive_int, metavar="N", help="DEM cells per side instead of [terrain] size_px")
    t.add_argument("--spacing", type=_positive_float, metavar="M",
                   help="DEM cell size (m) instead of [terrain] spacing_m")
    scene_cmd("render", "render a scene's frames with their ground truth", _cmd_render, frames=True, parallel=True)
    scene_cmd("run", "terrain, render, detect, identify, pose and score", _cmd_run, frames=True, parallel=True)
    d = scene_cmd("dataset", "a resumable training/testing dataset", _cmd_dataset, parallel=True)
    d.add_argument("--frames", type=_positive_int, metavar="N", required=True,
                   help="frames in all; those already in DIR are kept")

    r = sub.add_parser("report", help="write DIR/report.html from a run")
    r.add_argument("dir", type=Path, metavar="DIR")
    r.set_defaults(fn=_cmd_report)

    co = sub.add_parser("coco", help="write DIR/coco.json: a run's or dataset's rims as COCO detection labels")
    co.add_argument("dir", type=Path, metavar="DIR")
    co.add_argument("--rims", choices=("truth", "drawn"), default="truth",
                    help="the frame truth (the catalogue's surviving, whole rims; default), or every rim drawn on "
                         "the DEM in view (obscured and border-cut ones too, marked 'surviving' or not)")
    co.add_argument("--min-diameter", type=_number(float, lambda v: 0 <= v < float("inf"), "a number >= 0"),
                    default=0.0, metavar="PX", help="leave out rims of a smaller major axis (px)")
    co.add_argument("--out", type=_output_file, metavar="FILE.json", help="default DIR/coco.json")
    co.set_defaults(fn=_cmd_coco)

    det = sub.add_parser("detect", help="find craters in grayscale images",
                         description="Find the craters of IMAGE and write them to FILE.csv; with several images, "
                                     "--out is a folder that gets one STEM.csv per image.")
    det.add_argument("image", type=_input_file, nargs="+", metavar="IMAGE")
    det.add_argument("--out", type=_output_file_or_folder, required=True, metavar="FILE.csv|DIR")
    det.add_argument("--overlay", action="store_true",
                     help="also write each image with its detections drawn (blue), as a PNG beside its CSV")
    _detector_options(det)
    det.add_argument("--method", choices=["illumination", "edge_drawing"], default="illumination",
                     help="the illumination detector (default) or the seed paper's Edge Drawing baseline")
    det.add_argument("--rims", choices=["crest", "wall"], default="crest",
                     help="report each rim at its crest (default; craternav's catalogues) or at its inner walls' "
                          "steepest shading, where craters labelled by eye are often drawn (nav.adapt.wall_rims)")
    det.add_argument("--rim-scale", type=_number(float, lambda v: 0.1 <= v <= 10, "a factor in [0.1, 10]"),
                     default=1.0, metavar="FACTOR",
                     help="multiply the rims' semi-axes by this, after --rims (a size calibration from labelled "
                          "craters: nav.adapt.rim_scale_from_labels)")
    det.add_argument("--verifier", type=_input_file, metavar="MODEL.npz",
                     help="a verifier adapted to this kind of imagery (nav.adapt.adapt_verifier) instead of the "
                          "shipped one")
    det.set_defaults(fn=_cmd_detect)

    ad = sub.add_parser("adapt", help="adapt the detector's verifier to a kind of imagery from one labelled image")
    ad.add_argument("image", type=_input_file, metavar="IMAGE")
    ad.add_argument("labels", type=_input_file, metavar="LABELS.csv", help="every crater of the image: columns x,y,diameter (px)")
    ad.add_argument("--out", type=_output_file, required=True, metavar="MODEL.npz")
    _detector_options(ad, min_score=False)  # give detect the same --min-diameter
    ad.set_defaults(fn=_cmd_adapt, min_score=None)

    nv = sub.add_parser("navigate", help="detect, identify and pose images against a crater catalogue",
                        description="Detect the craters of IMAGE, identify them in CRATERS.csv and solve the "
                                    "camera pose; writes POSE.json, or DIR/STEM.json for each of several images "
                                    "(in order, the catalogue index built once). Exit status 1: an image got no "
                                    "verified pose.")
    nv.add_argument("image", type=_input_file, nargs="+", metavar="IMAGE")
    nv.add_argument("--catalogue", type=_input_file, required=True, metavar="CRATERS.csv",
                    help="columns id,x,y,z,diameter,nx,ny,nz (world metres; rim centre and rim-plane normal)")
    cam = nv.add_mutually_exclusive_group(required=True)
    cam.add_argument("--camera", type=_input_file, metavar="FILE.json", help="a JSON object with the intrinsics K (3x3 px), "
                                                                       "as a rendered frame's JSON has")
    cam.add_argument("--fov-deg", type=_number(float, lambda v: 0 < v < 180, "an angle in (0, 180) deg"),
                     metavar="DEG",
                     help="horizontal field of view: square pixels, principal point at the image centre")
    nv.add_argument("--out", type=_output_file_or_folder, required=True, metavar="POSE.json|DIR")
    nv.add_argument("--overlay", action="store_true",
                    help="also write each image as a PNG beside its JSON, with the catalogue's rims where the pose "
                         "puts them (green), the identified detections (blue) and the others (red)")
    nv.add_argument("--prior", type=_input_file, metavar="FILE.json",
                    help="a pose prior: R_cw, t_cw and optionally its 6x6 covariance (a POSE.json this command "
                         "wrote, or a frame JSON); lost in space when left out. With several images, every image's "
                         "prior; with --track, that of the images before the first pose")
    nv.add_argument("--track", action="store_true",
                    help="each image's prior follows the poses found so far at their constant velocity per image, "
                         "its covariance grown by the prior sigmas for each image ahead: a sequence's frames in order")
    nv.add_argument("--prior-position-sigma", type=_positive_float, metavar="M",
                    help="the prior's 1-sigma position error where it has no covariance, and with --track the "
                         "motion's per image beyond constant velocity (default: the loop's, [nav] "
                         "prior_position_sigma_m)")
    nv.add_argument("--prior-attitude-sigma", type=_positive_float, metavar="DEG",
                    help="the prior's 1-sigma attitude error where it has no covariance, and with --track the "
                         "motion's per image (default: the loop's, [nav] prior_attitude_sigma_deg)")
    nv.add_argument("--identify-min-score", type=_number(float, lambda v: 0 <= v <= 1, "a value in [0, 1]"),
                    metavar="P", help="smallest crater probability of the detections identification uses "
                                      "(default: the loop's, [nav] identify_min_score)")
    _detector_options(nv, prior=True)
    nv.add_argument("--verifier", type=_input_file, metavar="MODEL.npz", help="an adapted verifier, as for detect")
    nv.set_defaults(fn=_cmd_navigate, method="illumination")

    ct = sub.add_parser("catalogue", help="a planetary crater catalogue (latitude, longitude, diameter) as "
                                          "CRATERS.csv in a site's frame",
                        description="Convert the craters of LATLON.csv near a site to CONTRACT.md's craters.csv, in "
                                    "the site's frame (x east, y north, z up, metres, origin on the sphere at the "
                                    "site), the rims curving away with the body: the catalogue navigate takes.")
    ct.add_argument("table", type=_input_file, metavar="LATLON.csv")
    ct.add_argument("--site", type=_finite_float, nargs=2, required=True, metavar=("LAT", "LON"),
                    help="the site (deg, planetocentric latitude and east longitude)")
    ct.add_argument("--out", type=_output_file, required=True, metavar="CRATERS.csv")
    body = ct.add_mutually_exclusive_group(required=True)
    body.add_argument("--body", choices=("moon", "mars"), help="a sphere of the body's IAU mean radius")
    body.add_argument("--body-radius-km", type=_positive_float, metavar="KM")
    ct.add_argument("--within-km", type=_positive_float, required=True, metavar="KM",
                    help="keep the craters within this great-circle distance of the site (at most 60 deg of arc): "
                         "the area the camera may see, which bounds the catalogue index's size")
    ct.add_argument("--columns", nargs=4, default=["id", "lat", "lon", "diameter_km"],
                    metavar=("ID", "LAT", "LON", "DIAMETER_KM"),
                    help="the columns of id, latitude, east longitude (deg) and diameter (km); default id lat lon "
                         "diameter_km (Robbins' catalogues: CRATER_ID LAT_CIRC_IMG LON_CIRC_IMG DIAM_CIRC_IMG)")
    ct.set_defaults(fn=_cmd_catalogue)

    st = sub.add_parser("study", help="numerical studies")
    st_sub = st.add_subparsers(dest="study", required=True, metavar="STUDY")
    mc = st_sub.add_parser("montecarlo", help="the seed paper's Table 1 Monte Carlo")
    mc.add_argument("scene", type=Path, metavar="SCENE.toml")
    mc.add_argument("--out", type=_output_folder, required=True, metavar="DIR")
    mc.add_argument("--trials", type=_positive_int, metavar="N", help="trials per condition instead of the file's")
    mc.add_argument("--seed", type=_nonneg_int, help="the study's seed instead of the file's")
    mc.add_argument("--workers", type=_positive_int, metavar="N", help="processes instead of the file's")
    mc.add_argument("--quiet", action="store_true", help="no progress bar")
    mc.set_defaults(fn=_cmd_study)
    return p


def _note(message, category, filename, lineno, file=None, line=None) -> None:
    """A warning as the command line's one-line note, not Python's two lines with the source that warned."""
    print(f"craternav: note: {message}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``craternav`` console script."""
    import warnings

    try:
        args = _parser().parse_args(argv)
    except SystemExit as exc:  # argparse has printed its one-line error (or the help)
        return int(exc.code or 0)
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _note
            return args.fn(args)
    except KeyboardInterrupt:
        print("craternav: interrupted", file=sys.stderr)
        return 130
    except MemoryError:
        print("craternav: error: out of memory: the input asks for more than this machine has (a smaller scene, "
              "image or number of trials?)", file=sys.stderr)
        return 2
    except (ValueError, OSError) as exc:
        message = str(exc).splitlines()[0] if str(exc) else exc.__class__.__name__
        print(f"craternav: error: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
