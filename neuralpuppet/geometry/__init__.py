"""2D geometry at the bottom of the stack: polygons from masks, quality triangulation,
mesh measures (angles, areas, coverage), midpoint subdivision. numpy/scipy/shapely only,
no torch models and no file I/O.

Submodules:

- :mod:`neuralpuppet.geometry.polygon`      mask -> simplified polygon with holes
- :mod:`neuralpuppet.geometry.triangulate`  quality triangulation (built-in conforming
  Delaunay refinement; optional Shewchuk's Triangle backend)
- :mod:`neuralpuppet.geometry.mesh`         angles, signed areas, orientation, coverage,
  subdivision, connected components
"""
