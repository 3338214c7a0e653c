"""The seed's Table 1 geometry (Gao et al. 2015), shared by the conic and pose tests."""

import numpy as np
from scipy.spatial.transform import Rotation

from craternav.nav.types import Camera


def attitude_R_cw(angles_deg) -> np.ndarray:
    """R_cw of the nadir camera turned about its x, y, z axes by ``angles_deg`` (DEVELOPING.md's convention),
    written independently of ``craternav.scenes.frames.attitude_to_R_cw``."""
    return Rotation.from_euler("XYZ", angles_deg, degrees=True).as_matrix().T @ np.diag([1.0, -1.0, -1.0])


K = Camera.table1().K
R_TABLE1 = attitude_R_cw([5.73, 5.73, 11.46])
P_TABLE1 = np.array([1500.0, 1500.0, 2000.0])
