"""craternav.terrain: procedural cratered terrain and its true crater catalogue.

    >>> from craternav.terrain import TerrainParams, generate, write_terrain
    >>> tile = generate(TerrainParams(), seed=1)         # 1024 x 1024 cells at 2 m, lunar defaults
    >>> tile.surviving                                   # the navigation map (a CraterCatalogue)
    >>> vertices, faces = tile.mesh_arrays()             # world metres, for the renderer
    >>> write_terrain(tile, "out/terrain")               # CONTRACT.md's files, atomically

How a tile is made (`generate`): fractal base relief by spectral synthesis (`relief`); a crater population from a
power law or the Neukum production function with ages from an equilibrium or production model (`population`);
each crater's fresh shape from the body's morphometric laws (simple bowls, complex craters with flat floors and
central peaks), diffused for its age, stamped in formation order on the best-fit plane of the ground it lands on
(`morphology`, `generate.stamp_craters`); then the catalogue measured on the final surface (`catalogue`).

Grid (DEVELOPING.md): ``dem[i, j]`` is at ``x = x0 + j * spacing_m``, ``y = y0 - i * spacing_m``; row 0 is north and
the tile is centred on world (0, 0). Heights in metres, float32.

Files (`write_terrain` / `read_terrain`): ``dem.tif`` (float32 GeoTIFF), ``craters.csv`` (the surviving craters:
every row is a rim on the DEM), ``craters_all.csv`` (every drawn crater with its destroyed / erased / obscured
flags), ``terrain.ply`` (binary PLY mesh), ``terrain.json`` (parameters, seed, grid, counts, versions) and
``hillshade.png``.
"""

from .catalogue import COLUMNS, CraterCatalogue
from .generate import Terrain, generate, grid_origin, stamp_craters
from .io import read_terrain, write_terrain
from .params import BODIES, TerrainParams
from .population import Population, sample_population

__all__ = ["TerrainParams", "BODIES", "Terrain", "CraterCatalogue", "COLUMNS", "generate", "grid_origin",
           "stamp_craters", "Population", "sample_population", "write_terrain", "read_terrain"]
