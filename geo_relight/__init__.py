"""geo_relight: relight a single indoor RGB-D photo (Bao et al., Visual Informatics 2022).

The pipeline, one module per stage: :mod:`geo_relight.io` and
:mod:`geo_relight.camera` (formats, intrinsics), :mod:`geo_relight.geometry`
(Open3D cloud, normals, mesh), :mod:`geo_relight.refine` (§3.1),
:mod:`geo_relight.intrinsic` (§3.2), :mod:`geo_relight.sh`,
:mod:`geo_relight.envmap` and :mod:`geo_relight.relight` (§3.3), tied together
by :class:`geo_relight.scene.Scene`. ``import geo_relight`` stays light: Open3D
and pyvista are imported by the functions that need them.
"""

__version__ = "0.1.0"
