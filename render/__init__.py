"""craternav.render: Mitsuba 3 frames of a terrain mesh, and a navigation-camera sensor model."""

from .bsdfs import (BSDF_PARAMS, HapkeParams, LambertParams, LunarLambertParams, hapke_h, hapke_r,
                    lambert_r, lunar_lambert_r, make_bsdf_params, register_bsdfs)
from .geometry import backproject_depth, camera_center, crater_id_mask, sun_direction
from .io import write_png16
from .renderer import (SOLAR_CONSTANT_W_M2, SUN_ANGULAR_DIAMETER_DEG, Renderer, RenderResult,
                       mitsuba_camera_to_world, orient_faces_up)
from .sensor import SensorParams, auto_exposure_s, expose, fixed_pattern, photon_rate
from .variant import select_variant

__all__ = [
    "BSDF_PARAMS", "HapkeParams", "LambertParams", "LunarLambertParams", "Renderer", "RenderResult",
    "SOLAR_CONSTANT_W_M2", "SUN_ANGULAR_DIAMETER_DEG", "backproject_depth", "camera_center",
    "crater_id_mask", "hapke_h", "hapke_r", "lambert_r", "lunar_lambert_r", "make_bsdf_params",
    "mitsuba_camera_to_world", "orient_faces_up", "register_bsdfs", "select_variant", "sun_direction",
    "SensorParams", "auto_exposure_s", "expose", "fixed_pattern", "photon_rate", "write_png16",
]
